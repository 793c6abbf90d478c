"""The main renderer's camera output curve: ADC code -> output grey level.

Like a real camera's processing, it is neither linear nor a pure gamma: a soft highlight
shoulder in the linear domain, then a power law with a linear toe (value and slope
continuous at the joint, as broadcast transfer functions are built), quantised to the output
bit depth through a lookup table on ADC codes.
"""

from __future__ import annotations

import numpy as np

from space.response import InverseResponse
from space.sim.profiles import ResponseModel


class ToneCurve:
    """Forward curve ``y = f(x)``, ``x`` = ADC code / ADC max, ``y`` in [0, 1]."""

    def __init__(self, model: ResponseModel, adc_bits: int) -> None:
        self.model = model
        self.adc_max = 2**adc_bits - 1
        self.out_max = 2**model.output_bits - 1
        g, xt = model.exponent, model.toe_end
        self._beta = xt**g * (1 - g) / (1 - xt**g * (1 - g))
        self._slope = (1 + self._beta) * g * xt ** (g - 1)
        self._shoulder_top = self._shoulder(np.array(1.0))
        codes = np.arange(self.adc_max + 1) / self.adc_max
        out = np.rint(self.forward(codes) * self.out_max)
        self.lut = out.astype(np.uint8 if model.output_bits <= 8 else np.uint16)

    def _shoulder(self, x: np.ndarray) -> np.ndarray:
        k, w = self.model.knee, self.model.shoulder_width
        return np.where(x <= k, x, k + w * (1 - np.exp(-(np.maximum(x, k) - k) / w)))

    def forward(self, x: np.ndarray) -> np.ndarray:
        """(...) normalised ADC values in [0, 1] -> (...) output values in [0, 1]."""
        s = self._shoulder(np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0))
        s = s / self._shoulder_top
        g, xt = self.model.exponent, self.model.toe_end
        power = (1 + self._beta) * np.maximum(s, xt) ** g - self._beta
        return np.where(s < xt, self._slope * s, power)

    def inverse(self, y: np.ndarray) -> np.ndarray:
        """(...) output values in [0, 1] -> normalised ADC values, the exact inverse."""
        y = np.clip(np.asarray(y, dtype=np.float64), 0.0, 1.0)
        g, xt = self.model.exponent, self.model.toe_end
        yt = self._slope * xt
        s = np.where(y < yt, y / self._slope, ((y + self._beta) / (1 + self._beta)) ** (1 / g))
        s = s * self._shoulder_top
        k, w = self.model.knee, self.model.shoulder_width
        inside = np.clip(1 - (s - k) / w, 1e-300, None)
        return np.where(s <= k, s, k - w * np.log(inside))

    def inverse_response(self, saturation_level: int = -1) -> InverseResponse:
        """The true inverse as a table: output level -> normalised ADC value (linear in the
        collected charge, offset by the black level, which cancels in differences)."""
        levels = np.arange(self.out_max + 1) / self.out_max
        table = self.inverse(levels)
        table[0] = 0.0
        return InverseResponse(
            self.model.output_bits, np.maximum.accumulate(table), saturation_level
        )
