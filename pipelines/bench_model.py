"""Benchmark the RiskWorld network: parameter counts and batch-1 latency for K = 1..24 (JSON lines).

Same as ``riskworld bench``; see ``--help``. Examples:

    python pipelines/bench_model.py                                   # tiny size on CPU, ~1-2 min
    python pipelines/bench_model.py --size paper --device cuda
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from riskworld_model.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
