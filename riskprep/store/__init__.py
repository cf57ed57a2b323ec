"""The risk cache on disk: `layout` (names, paths), `reader` (`RiskCache`), `writer` (builds)."""

from riskprep.store.reader import RiskCache

__all__ = ["RiskCache"]
