"""The raster convention (the Frames section of docs/cache.md), the one metres <-> cells helper
every kernel uses.

An array ``[..., H, W]`` covers ``x in [x_min, x_min + W*res)`` and ``y in (y_max - H*res, y_max]``.
Row 0 is the far-forward edge; cell (i, j) has its centre at ``x = x_min + (j + 0.5) * res``,
``y = y_max - (i + 0.5) * res``. A picture of the array is a map with forward up.

Kernels receive the grid as the tuple ``(x_min, y_max, res, H, W)`` (`RasterGrid.params`) and
convert with `col_of_x` / `row_of_y` (continuous cell coordinates: the centre of cell j is
``j + 0.5``) and `cell_x` / `cell_y` (metric centre of a cell). Kernels skip input they cannot
rasterize (a non-finite coordinate or value, a size <= 0: see `valid_box`) instead of painting it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from riskprep.spec import GridSpec


@njit(cache=True, inline="always")
def col_of_x(x: float, x_min: float, res: float) -> float:
    """Continuous column coordinate of metric x (cell j spans [j, j + 1))."""
    return (x - x_min) / res


@njit(cache=True, inline="always")
def row_of_y(y: float, y_max: float, res: float) -> float:
    """Continuous row coordinate of metric y (cell i spans [i, i + 1); row 0 is forward)."""
    return (y_max - y) / res


@njit(cache=True, inline="always")
def cell_x(j: int, x_min: float, res: float) -> float:
    """Metric x of the centre of column j."""
    return x_min + (j + 0.5) * res


@njit(cache=True, inline="always")
def cell_y(i: int, y_max: float, res: float) -> float:
    """Metric y of the centre of row i."""
    return y_max - (i + 0.5) * res


@njit(cache=True, inline="always")
def clip_cells(c: float, n: int) -> float:
    """Continuous cell coordinate c clipped to [-1, n + 1] (NaN to -1) before it becomes an index.

    Compiled ``int()`` of a NaN or of a float beyond the int64 range is undefined (LLVM poison,
    which ``min``/``max`` do not tame: it wrote out of bounds); of a clipped float it is exact.
    """
    return min(c, n + 1.0) if c > -1.0 else -1.0


@njit(cache=True, inline="always")
def cell_span(lo: float, hi: float, n: int) -> tuple[int, int]:
    """Cells [a, b) whose centres (k + 0.5) may lie in the continuous interval [lo, hi],
    clipped to [0, n)."""
    a = max(int(math.floor(clip_cells(lo - 0.5, n))), 0)
    b = min(int(math.ceil(clip_cells(hi - 0.5, n))) + 1, n)
    return a, b


@njit(cache=True, inline="always")
def valid_box(x: float, y: float, yaw: float, length: float, width: float) -> bool:
    """Whether a box has a finite pose and finite sizes > 0; the kernels skip every other box."""
    return (
        math.isfinite(x)
        and math.isfinite(y)
        and math.isfinite(yaw)
        and 0.0 < length < math.inf
        and 0.0 < width < math.inf
    )


@dataclass(frozen=True)
class RasterGrid:
    """A grid in the planning frame (see the module docstring).

    Attributes:
        x_min: left edge, metres.
        y_max: forward edge, metres.
        res: cell size, metres.
        height: H rows.
        width: W columns.
    """

    x_min: float
    y_max: float
    res: float
    height: int
    width: int

    @classmethod
    def from_spec(cls, grid: GridSpec) -> RasterGrid:
        return cls(grid.x_min, grid.y_max, grid.resolution, grid.height, grid.width)

    @property
    def params(self) -> tuple[float, float, float, int, int]:
        """``(x_min, y_max, res, H, W)`` for the numba kernels."""
        return (self.x_min, self.y_max, self.res, self.height, self.width)

    @property
    def x_max(self) -> float:
        return self.x_min + self.width * self.res

    @property
    def y_min(self) -> float:
        return self.y_max - self.height * self.res

    def centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Metric cell centres ``(X, Y)``, each (H, W) float64."""
        xs = self.x_min + (np.arange(self.width) + 0.5) * self.res
        ys = self.y_max - (np.arange(self.height) + 0.5) * self.res
        return np.meshgrid(xs, ys)

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the cell containing metric (x, y)."""
        return int(math.floor((self.y_max - y) / self.res)), int(
            math.floor((x - self.x_min) / self.res)
        )
