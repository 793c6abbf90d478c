"""User-facing errors: one line that names what is wrong and where."""


class SpaceError(Exception):
    """Base of every error the product reports to a user as a single line."""


class FrameFolderError(SpaceError):
    """A frame folder (frames.csv plus images) is malformed."""


class CalibrationError(SpaceError):
    """A calibration file is missing, malformed, or a calibration cannot be computed."""


class ConfigError(SpaceError):
    """A room configuration file is malformed."""
