"""Dataset adapters that write canonical logs, and the reader for them."""

from riskprep.sources.base import CanonicalLogs, ExtractSummary, LogsError, Skip, open_logs

__all__ = ["CanonicalLogs", "ExtractSummary", "LogsError", "Skip", "open_logs"]
