"""The one error hierarchy of riskprep and riskworld_model.

Every error either package raises on purpose (bad input, a missing, stale or corrupted file, a
full or read-only disk) is a `RiskprepError`. The console scripts (`riskprep.commands.run`) print
those, and ``FileNotFoundError`` / ``PermissionError``, as one line naming the record or file and
exit with status 1 (``--traceback`` shows the traceback too); anything else is a bug and keeps its
traceback. The subclasses that replace a builtin also derive from it (``ValueError``,
``KeyError``, ``RuntimeError``), so code catching the builtin keeps working.

=====================  ======================================================================
class                  raised for
=====================  ======================================================================
`InputError`           an invalid option or argument (a command-line value, a config field)
`SpecError`            a cache spec TOML: unknown or missing key, wrong type, invalid value
`LogsError`            canonical logs: missing, unfinished, from another extractor version,
                       inconsistent tables (duplicated tokens, NaN poses, unordered times)
`UnknownSampleError`   a sample token that the logs do not hold
`DatarootError`        a nuScenes dataroot that cannot be read
`CodebookError`        a codebook JSON that is malformed or from another spec
`CacheError`           a cache: missing, unfinished, locked, stale, corrupted, or a write that
                       failed (disk full, read-only)
`PredictionError`      a predictions file that does not match the cache or the protocol
`CheckpointError`      a checkpoint: truncated, not a checkpoint, or from another model
=====================  ======================================================================
"""

from __future__ import annotations


class RiskprepError(Exception):
    """Base of every error riskprep and riskworld_model raise on purpose."""

    def __str__(self) -> str:  # the message alone, also for the KeyError subclasses
        return str(self.args[0]) if self.args else ""


class InputError(RiskprepError, ValueError):
    """An invalid option or argument."""


class SpecError(RiskprepError, ValueError):
    """A spec file is malformed: unknown or missing key, wrong type, or an invalid value."""


class LogsError(RiskprepError, RuntimeError):
    """Canonical logs are missing, from another schema or extractor version, or inconsistent."""


class UnknownSampleError(LogsError, KeyError):
    """A sample token that the canonical logs do not hold."""


class DatarootError(RiskprepError, RuntimeError):
    """The dataroot cannot be read; the message names the file or record at fault."""


class CodebookError(RiskprepError, ValueError):
    """A codebook file is malformed, from another spec, or cannot be fitted."""


class CacheError(RiskprepError, RuntimeError):
    """A cache is missing, unfinished, from another schema, spec or content version, locked,
    corrupted, or could not be written."""


class PredictionError(RiskprepError, ValueError):
    """Predictions do not match the cache (missing or unknown tokens, wrong shape, non-finite)."""


class CheckpointError(RiskprepError, RuntimeError):
    """A checkpoint is truncated, is not a RiskWorld checkpoint, or does not fit the model."""
