"""riskprep: nuScenes -> canonical logs -> driving-risk-field caches (zarr v3 + parquet + manifest).

Nothing in this package imports torch. Reading a finished cache needs only numpy, pyarrow and zarr.
"""

import os
from pathlib import Path

__version__ = "0.1.0"

NUMBA_KEY_PREFIX = "riskprep-"


def _key_numba_cache() -> None:
    """Point ``NUMBA_CACHE_DIR`` (when set) at a subfolder named by a digest of the kernels' sources
    (``riskprep/raster/``, where every numba function lives).

    numba's on-disk cache checks only the file that defines a kernel, so after an edit to a helper
    that a kernel inlines from another file (``riskprep/raster/grid.py``, say) it would load the old
    machine code and build other bytes without a word. Keyed by the kernels' sources, an edited
    raster package compiles afresh once; an edit elsewhere keeps the compiled kernels. Runs on
    import, before any module imports numba; child processes inherit the keyed folder.
    """
    base = os.environ.get("NUMBA_CACHE_DIR")
    if not base or Path(base).name.startswith(NUMBA_KEY_PREFIX):
        return
    from riskprep.versions import sources_digest

    os.environ["NUMBA_CACHE_DIR"] = str(
        Path(base) / f"{NUMBA_KEY_PREFIX}{sources_digest('raster')}"
    )


_key_numba_cache()


def __getattr__(name: str):
    """``from riskprep import RiskCache`` without importing the store (zarr) for every import."""
    if name == "RiskCache":
        from riskprep.store.reader import RiskCache

        return RiskCache
    raise AttributeError(f"module 'riskprep' has no attribute {name!r}")
