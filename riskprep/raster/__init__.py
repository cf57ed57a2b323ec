"""numba kernels over plain arrays, one concern per file. All use the convention of `grid`."""
