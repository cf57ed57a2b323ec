"""JSON lines printed by parallel processes into one shared pipe stay whole (torchrun ranks do this)."""

import json
import os
import subprocess
import sys

WRITER = ("import sys\nfrom riskprep.commands import print_json_line\n"
          "for i in range(800): print_json_line({'writer': int(sys.argv[1]), 'i': i, 'pad': 'x' * 300})")


def test_json_lines_of_two_unbuffered_processes_never_interleave():
    # Unbuffered (as under PYTHONUNBUFFERED=1 in CI), print() writes the text and the newline
    # separately, and two processes' lines then run together; one write per line cannot.
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    read, write = os.pipe()
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(w)], stdout=write, env=env) for w in (0, 1)]
    os.close(write)
    with os.fdopen(read) as f:
        lines = f.read().splitlines()
    assert [p.wait() for p in procs] == [0, 0]
    rows = [json.loads(line) for line in lines]
    for w in (0, 1):
        assert [r["i"] for r in rows if r["writer"] == w] == list(range(800))
