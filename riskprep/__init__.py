"""riskprep: nuScenes -> canonical logs -> driving-risk-field caches (zarr v3 + parquet + manifest).

Nothing in this package imports torch. Reading a finished cache needs only numpy, pyarrow and zarr.
"""

__version__ = "0.1.0"
