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

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def read_table(source: str | Path | pa.NativeFile) -> pa.Table:
    """The parquet table in ``source`` (a path or an Arrow file), decoded in the calling thread."""
    with pq.ParquetFile(source, pre_buffer=False) as file:
        return file.read(use_threads=False)


def read_rows(source: str | Path, start: int, stop: int) -> pa.Table:
    """Rows ``start:stop`` of the parquet table in ``source``, decoding only the row groups that
    hold them (so that reading a window of a large table costs memory of the window and of at most
    two row groups, not of the table), in the calling thread as `read_table`."""
    with pq.ParquetFile(source, pre_buffer=False) as file:
        meta = file.metadata
        if not 0 <= start <= stop <= meta.num_rows:
            raise IndexError(f"{source}: rows {start}:{stop} outside 0:{meta.num_rows}")
        if stop == start:
            return file.schema_arrow.empty_table()
        ends = np.cumsum([meta.row_group(g).num_rows for g in range(meta.num_row_groups)])
        first, last = (int(np.searchsorted(ends, r, side="right")) for r in (start, stop - 1))
        table = file.read_row_groups(list(range(first, last + 1)), use_threads=False)
        offset = int(ends[first - 1]) if first else 0
        return table.slice(start - offset, stop - start)
