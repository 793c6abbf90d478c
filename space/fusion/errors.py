"""The error the fusion core reports for input it cannot use."""

from space.errors import SpaceError


class FusionError(SpaceError):
    """Observations, tracker input or identity codes that the fusion cannot work with."""
