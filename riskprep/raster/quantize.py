"""Quantization of arrays to their storage form (`riskprep.schema.ArraySpec` dtype and scale): the
writer's side, beside its one-pass uint8 kernel. The reading side (`riskprep.schema.dequantize`)
needs neither this module nor numba."""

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


def quantize(value: np.ndarray, dtype: str, scale: float | None) -> np.ndarray:
    """Storage form of an array (`riskprep.schema.ArraySpec` ``dtype`` and ``scale``):
    ``floor(clip(x / scale) + 0.5)`` as uint8 for quantized fields (round half up, one pass), a
    cast otherwise (``value`` itself when it has the dtype already)."""
    value = np.asarray(value)
    if scale is not None:
        if dtype != "uint8":
            raise ValueError(f"quantized arrays are stored as uint8, not {dtype}")
        return to_uint8(np.ascontiguousarray(value, dtype=np.float32), 1.0 / scale)
    return value.astype(dtype, copy=False)
