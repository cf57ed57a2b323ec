"""The reproduction benchmark: town -> cache -> 3 training seeds -> Tables II and III with paired
bootstrap CIs -> report/repro.md and report/repro.json. Same as ``riskworld repro``; see ``--help``.

    python pipelines/repro.py --profile cpu                  # about 45 minutes on 2 CPU cores
    python pipelines/repro.py --profile gpu --device cuda    # the paper size, a longer schedule
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from riskworld_model.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["repro", *sys.argv[1:]]))
