"""uint8 quantization of a float array in one pass (`riskprep.schema.quantize` calls it)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def to_uint8(value: np.ndarray, inv_scale: float) -> np.ndarray:
    """``floor(clip(value * inv_scale + 0.5, 0, 255))`` as uint8: round half up, clipped."""
    flat = value.ravel()
    out = np.empty(flat.shape[0], dtype=np.uint8)
    for i in range(flat.shape[0]):
        out[i] = np.uint8(min(max(flat[i] * inv_scale + 0.5, 0.0), 255.0))  # round half up, clipped
    return out.reshape(value.shape)
