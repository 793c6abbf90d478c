"""The inverse camera response ``g`` as a lookup table: grey level -> relative irradiance.

A camera maps accumulated sensor irradiance (irradiance x exposure time) to grey levels
through a nonlinear response; radiometry needs the inverse. It is stored as one value per
grey level (design §6: ``[response] bits, inverse = [...]``), so linearising an image is a
single table lookup whatever the model that produced the table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from space.errors import CalibrationError


@dataclass(frozen=True, eq=False)
class InverseResponse:
    """Inverse response table.

    ``inverse``: (2**bits,) float64, non-decreasing, relative irradiance per grey level,
    about 0 at the black level (levels below it may be slightly negative).
    ``saturation_level``: the lowest grey level that counts as saturated (carries no
    radiometric information); defaults to the top level.
    """

    bits: int
    inverse: np.ndarray
    saturation_level: int = -1

    def __post_init__(self) -> None:
        table = np.asarray(self.inverse, dtype=np.float64)
        if not 1 <= self.bits <= 16:
            raise CalibrationError(f"response: bits must be 1..16, got {self.bits}")
        if table.shape != (2**self.bits,):
            raise CalibrationError(
                f"response: inverse has {table.size} values, {2**self.bits} expected for "
                f"{self.bits} bits"
            )
        if not np.all(np.isfinite(table)):
            raise CalibrationError("response: inverse holds values that are not finite")
        if np.any(np.diff(table) < 0):
            raise CalibrationError("response: inverse is not non-decreasing")
        table.setflags(write=False)
        object.__setattr__(self, "inverse", table)
        level = self.saturation_level if self.saturation_level >= 0 else 2**self.bits - 1
        object.__setattr__(self, "saturation_level", int(level))
        object.__setattr__(self, "_table32", table.astype(np.float32))

    @classmethod
    def identity(cls, bits: int) -> InverseResponse:
        """A linear camera: grey level / top level."""
        levels = 2**bits
        return cls(bits, np.arange(levels, dtype=np.float64) / (levels - 1))

    def linearise(self, image: np.ndarray) -> np.ndarray:
        """``image``: integer grey levels of any shape -> float32 relative irradiance."""
        if image.dtype.kind not in "ui":
            raise CalibrationError(f"response: image of type {image.dtype} is not integer")
        if image.dtype.itemsize * 8 > self.bits and image.size and int(image.max()) >= 2**self.bits:
            raise CalibrationError(
                f"response: grey level {int(image.max())} exceeds the {self.bits}-bit table"
            )
        return np.take(self._table32, image)

    def saturated(self, image: np.ndarray) -> np.ndarray:
        """Boolean mask of pixels at or above the saturation level."""
        return image >= self.saturation_level
