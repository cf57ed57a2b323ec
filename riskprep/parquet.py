"""Parquet reads that start no Arrow thread pool.

``pyarrow.parquet.read_table`` starts a worker of one of Arrow's global thread pools even with
``use_threads=False`` (its dataset layer, and the pre-buffering of column chunks, which reads on the
I/O pool). With torch loaded in the same process, that pool's teardown at interpreter exit can race
and abort the process ("terminate called without an active exception", exit status -6 / 134): 33 of
120 short runs on 2 busy cores, 0 of 120 when reading as `read_table` below does (apache/arrow#34314
describes the same abort). The tables riskprep reads are small, so decoding them in the calling
thread costs nothing worth having.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


def read_table(source: str | Path | pa.NativeFile) -> pa.Table:
    """The parquet table in ``source`` (a path or an Arrow file), decoded in the calling thread."""
    with pq.ParquetFile(source, pre_buffer=False) as file:
        return file.read(use_threads=False)
