"""riskprep: nuScenes -> canonical logs -> driving-risk-field caches (zarr v3 + parquet + manifest).

Nothing in this package imports torch. Reading a finished cache needs only numpy, pyarrow and zarr.
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    """``from riskprep import RiskCache`` without importing the store (zarr) for every import."""
    if name == "RiskCache":
        from riskprep.store import RiskCache

        return RiskCache
    raise AttributeError(f"module 'riskprep' has no attribute {name!r}")
