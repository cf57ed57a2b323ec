"""README.md's generated tables equal what their generators give: the "Arrays per sample" table
from riskprep/schema.py (pipelines/readme_arrays.py) and the benchmark table from the committed
`make bench` run docs/results/bench.jsonl (pipelines/bench_report.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BENCH = ROOT / "docs" / "results" / "bench.jsonl"


@pytest.fixture
def pipelines(monkeypatch):
    """pipelines/ on sys.path, as when its scripts run (it is not a package)."""
    monkeypatch.syspath_prepend(str(ROOT / "pipelines"))
    import bench_report
    import readme_arrays
    import readme_tables

    return readme_tables, readme_arrays, bench_report


def test_readme_arrays_table_matches_schema(pipelines):
    readme_tables, readme_arrays, _ = pipelines
    from riskprep.schema import sample_arrays
    from riskprep.spec import load_spec

    in_readme = readme_tables.block(README.read_text(), readme_arrays.BLOCK)
    assert in_readme == readme_arrays.arrays_block(), (
        "README.md's arrays table differs from riskprep/schema.py; regenerate it with: "
        f"{readme_arrays.COMMAND}"
    )
    # one row per stored array, in storage order
    names = [
        line.split("|")[1].strip().strip("`")
        for line in in_readme.splitlines()
        if line.startswith("| `")
    ]
    assert names == list(sample_arrays(load_spec(readme_arrays.SPEC)))


def test_symbolic_shapes(pipelines):
    _, readme_arrays, _ = pipelines
    shapes = readme_arrays.symbolic_shapes()
    assert shapes["risk_hist"] == ("T_h", "C", "H", "W")
    assert shapes["fut_boxes"] == ("B", "T+1", "6")
    assert shapes["command"] == ()
    assert readme_arrays._dtype("uint8", 1 / 255) == "uint8, x1/255"
    assert readme_arrays._dtype("float16", None) == "float16"


def test_readme_bench_table_matches_committed_run(pipelines):
    readme_tables, _, bench_report = pipelines
    runs = bench_report.read_runs([BENCH])
    expected = bench_report.report(runs, bench_report.command_for([BENCH]))
    assert readme_tables.block(README.read_text(), bench_report.BLOCK) == expected, (
        "README.md's benchmark table differs from docs/results/bench.jsonl; regenerate it with: "
        f"{bench_report.command_for([BENCH])}"
    )
    # the committed run is a whole `make bench`: every row of the table is there
    assert len(runs) == 1 and runs[0].machine is not None
    assert len(bench_report.table_rows(runs)) == len(bench_report.ROWS)


def _line(**kw) -> str:
    return json.dumps(kw)


def test_bench_report_runs_ranges_and_check(pipelines, tmp_path):
    readme_tables, _, bench_report = pipelines
    machine = {"cpu": "Test CPU", "logical_cpus": 4, "usable_cpus": 2, "git_rev": "abc", "date": ""}
    runs = [
        [
            _line(bench="machine", **machine),
            _line(bench="devkit_frame", speedup=speedup, target_speedup=20),
            _line(bench="extract", samples=640, seconds=1.0, samples_per_s=640.0),
            _line(bench="cache_size", bytes_per_sample=80_400, target_bytes_per_sample=150_000),
        ]
        for speedup in (31.2, 27.9)
    ]
    jsonl = tmp_path / "bench.jsonl"
    jsonl.write_text("\n".join(runs[0] + runs[1]) + "\n")
    parsed = bench_report.read_runs([jsonl])
    assert len(parsed) == 2
    rows = bench_report.table_rows(parsed)
    # only the figures the lines carry; `bench_build.py`'s extract line is not the extraction row
    assert rows == [
        ("vs devkit `get_map_mask` (8 layers) + cv2 boxes, same frames", "28-31x faster", ">= 20x"),
        ("stored bytes per sample, default spec", "80 KB", "<= 150 KB"),
    ]
    text = " ".join(bench_report.report(parsed, "CMD").split())
    assert "2 `make bench` runs" in text and "Test CPU, 2 of 4 logical CPUs usable" in text
    one = " ".join(bench_report.report(parsed[:1], "CMD").split())
    assert "31x faster" in one and "one `make bench` run" in one
    assert "no line for `raster_sample`" in one and "`model_k_scaling` (bf16)" in one

    readme = tmp_path / "README.md"
    begin, end = readme_tables.markers(bench_report.BLOCK)
    readme.write_text(f"# T\n\nbefore\n\n{begin}\nold\n{end}\n\nafter\n")
    script = [sys.executable, str(ROOT / "pipelines" / "bench_report.py"), str(jsonl)]
    done = subprocess.run([*script, "--check", str(readme)], capture_output=True, text=True)
    assert done.returncode == 1 and "--write README.md" in done.stdout
    done = subprocess.run([*script, "--write", str(readme)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    written = readme.read_text()
    assert written.startswith("# T\n\nbefore\n\n") and written.endswith(f"{end}\n\nafter\n")
    assert "28-31x faster" in written and "old" not in written
    done = subprocess.run([*script, "--check", str(readme)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout

    jsonl.write_text("not json\n")
    done = subprocess.run(script, capture_output=True, text=True)
    assert done.returncode == 1 and "bench.jsonl:1: not a JSON line" in done.stderr


def test_markers_must_be_unique(pipelines):
    readme_tables, _, _ = pipelines
    begin, end = readme_tables.markers("x")
    with pytest.raises(ValueError, match="exactly one"):
        readme_tables.block(f"{begin}\n{end}\n{begin}\n{end}\n", "x")
    with pytest.raises(ValueError, match="before"):
        readme_tables.block(f"{end}\n{begin}\n", "x")
    assert readme_tables.replace_block(f"a\n{begin}\nold\n{end}\nb", "x", "new") == (
        f"a\n{begin}\nnew\n{end}\nb"
    )


def test_machine_line(pipelines):
    script = ROOT / "pipelines" / "bench_common.py"
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    line = json.loads(done.stdout)
    assert line["bench"] == "machine" and line["cpu"] and line["usable_cpus"] >= 1
