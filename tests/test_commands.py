"""The console-script scaffolding: JSON lines of parallel processes stay whole; expected errors
print one line, bugs keep their traceback."""

import json
import os
import subprocess
import sys

WRITER = (
    "import sys\nfrom riskprep.commands import print_json_line\n"
    "for i in range(800): print_json_line({'writer': int(sys.argv[1]), 'i': i, 'pad': 'x' * 300})"
)


def test_json_lines_of_two_unbuffered_processes_never_interleave():
    # Unbuffered (as under PYTHONUNBUFFERED=1 in CI), print() writes the text and the newline
    # separately, and two processes' lines then run together; one write per line cannot.
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    read, write = os.pipe()
    procs = [
        subprocess.Popen([sys.executable, "-c", WRITER, str(w)], stdout=write, env=env)
        for w in (0, 1)
    ]
    os.close(write)
    with os.fdopen(read) as f:
        lines = f.read().splitlines()
    assert [p.wait() for p in procs] == [0, 0]
    rows = [json.loads(line) for line in lines]
    for w in (0, 1):
        assert [r["i"] for r in rows if r["writer"] == w] == list(range(800))


def _commands(exc: BaseException):
    def fail(args):
        raise exc

    return {"go": ("raise", lambda p: None, fail)}


def test_expected_errors_are_one_line_and_bugs_keep_their_traceback(capsys):
    import pytest

    from riskprep.commands import run
    from riskprep.errors import CacheError, InputError, RiskprepError, UnknownSampleError

    for exc in (
        CacheError("/x/cache: shard 3 is corrupted"),
        InputError("--steps must be >= 1"),
        UnknownSampleError("sample abc not in canonical logs /l"),
        FileNotFoundError(2, "No such file", "/y"),
        PermissionError(13, "Permission denied", "/z"),
    ):
        assert isinstance(exc, (RiskprepError, OSError))
        assert run("tool", "", _commands(exc), ["go"]) == 1
        err = capsys.readouterr().err
        assert (
            err.count("\n") == 1 and err.startswith("tool go: error: ") and "Traceback" not in err
        ), err
    assert "sample abc not in canonical logs /l" in str(
        UnknownSampleError("sample abc not in canonical logs /l")
    )
    assert run("tool", "", _commands(CacheError("/x: bad")), ["--traceback", "go"]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and err.rstrip().endswith(
        "tool go: error: /x: bad"
    )
    for bug in (ValueError("a bug"), KeyError("k"), RuntimeError("r"), ZeroDivisionError()):
        with pytest.raises(type(bug)):  # never dressed up as a user error
            run("tool", "", _commands(bug), ["go"])


def test_a_dataloader_worker_error_prints_the_workers_own_message(capsys):
    from riskprep.commands import run
    from riskprep.errors import CacheError

    wrapped = CacheError(
        "Caught CacheError in DataLoader worker process 0.\nOriginal Traceback (most recent call "
        'last):\n  File "x.py", line 1, in f\n'
        "riskprep.errors.CacheError: /c: shard 2 is corrupted\n"
    )
    assert run("tool", "", _commands(wrapped), ["go"]) == 1
    assert capsys.readouterr().err == "tool go: error: /c: shard 2 is corrupted\n"
