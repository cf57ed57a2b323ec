"""The generated tables of the documentation equal what their generators give: the "Arrays per
sample" table of docs/cache.md from riskprep/schema.py (pipelines/readme_arrays.py) and the
benchmark table of docs/benchmarks.md from the committed `make bench` run docs/results/bench.jsonl
(pipelines/bench_report.py), the PDM-score tables of the README from docs/results/pdms-*.json
(pipelines/pdms_report.py); no other page holds a generated block."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CACHE_PAGE = ROOT / "docs" / "cache.md"
BENCH_PAGE = ROOT / "docs" / "benchmarks.md"
BENCH = ROOT / "docs" / "results" / "bench.jsonl"


@pytest.fixture
def pipelines(monkeypatch):
    """pipelines/ on sys.path, as when its scripts run (it is not a package)."""
    monkeypatch.syspath_prepend(str(ROOT / "pipelines"))
    import bench_report
    import readme_arrays
    import readme_tables

    return readme_tables, readme_arrays, bench_report


PDMS_RESULTS = sorted((ROOT / "docs" / "results").glob("pdms-*.json"))


def test_readme_arrays_table_matches_schema(pipelines):
    readme_tables, readme_arrays, _ = pipelines
    from riskprep.schema import sample_arrays
    from riskprep.spec import load_spec

    in_readme = readme_tables.block(CACHE_PAGE.read_text(), readme_arrays.BLOCK)
    assert CACHE_PAGE == ROOT / readme_arrays.PAGE
    assert in_readme == readme_arrays.arrays_block(), (
        "docs/cache.md's arrays table differs from riskprep/schema.py; regenerate it with: "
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
    assert BENCH_PAGE == ROOT / bench_report.PAGE
    assert readme_tables.block(BENCH_PAGE.read_text(), bench_report.BLOCK) == expected, (
        "docs/benchmarks.md's benchmark table differs from docs/results/bench.jsonl; regenerate "
        "it with: "
        f"{bench_report.command_for([BENCH])}"
    )
    # each committed run is a whole `make bench`: every row of the table is there, each data row
    # once per data source (a run whose lines name no source is a synthetic one)
    assert runs and all(run.machine is not None for run in runs)
    sources = bench_report.table_sources(runs)
    assert all(sources == bench_report.expected_sources(run) for run in runs)
    assert len(bench_report.table_rows(runs)) == sum(
        len(sources) if row.data else 1 for row in bench_report.ROWS
    )
    for run in runs:
        assert not [(s, n) for s, n in bench_report.missing(run) if s is not None]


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
    assert done.returncode == 1 and "--write docs/benchmarks.md" in done.stdout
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


def _loader_lines(rate: float, firsts: list[float], defaults: bool) -> list[str]:
    """The loader lines of one run: rates ``rate`` + k, first batches ``firsts`` in line order."""
    fields = ["network_inputs", *(["defaults"] if defaults else []), "all_arrays"]
    settings = [(kind, f) for kind in ("map_style", "streaming") for f in fields]
    return [
        _line(
            bench=f"loader_{kind}",
            fields=f,
            workers=2,
            batch=16,
            samples_per_s=rate + k,
            first_batch_s=first,
            target_samples_per_s=600 if f == "all_arrays" else 1000,
            target_first_batch_s=2.0,
        )
        for k, ((kind, f), first) in enumerate(zip(settings, firsts, strict=True))
    ]


def test_bench_report_loader_rows_over_runs(pipelines, tmp_path):
    _, _, bench_report = pipelines
    old = [0.31, 0.12, 0.45, 0.2]  # a run from before the defaults read set: four loaders
    new = [0.08, 0.05, 0.9, 0.3, 0.07, 0.11]
    jsonl = tmp_path / "bench.jsonl"
    lines = [
        _line(bench="machine", cpu="A", logical_cpus=2, usable_cpus=2),
        *_loader_lines(700.0, old, defaults=False),
        _line(bench="machine", cpu="A", logical_cpus=2, usable_cpus=2),
        *_loader_lines(1500.0, new, defaults=True),
    ]
    jsonl.write_text("\n".join(lines) + "\n")
    rows = {a: (b, c) for a, b, c in bench_report.table_rows(bench_report.read_runs([jsonl]))}
    # each figure ranges over the runs that have it; the first batch over every loader of both
    measured, target = rows["loader, 2 workers, batch 16, network inputs / defaults / all arrays"]
    assert measured == (
        "map-style 700-1,500 / 1,501 / 701-1,502, streaming 702-1,503 / 1,504 / 703-1,505 samples/s"
    )
    assert target == ">= 1,000 (all arrays >= 600)"
    first = min(old + new), max(old + new)
    assert rows["time to first batch (those loaders)"] == (
        f"{first[0]:.2f}-{first[1]:.2f} s",
        "< 2 s",
    )


REAL = {"source": "real", "dataroot": "nuscenes_mini_real", "version": "v1.0-mini"}


def _source_lines(
    fields: dict, speedup: float, ms: float, vertices: dict, samples: int, **devkit
) -> list:
    """The raster, devkit and extraction lines of one source (``devkit``: more devkit fields)."""
    return [
        _line(
            bench="raster_sample",
            **fields,
            grid=[128, 128],
            actors_per_frame=45.2,
            map_vertices=sum(vertices.values()),
            map_vertices_per_location=vertices,
            history=4,
            ms_per_frame_amortized=ms,
            target_ms_per_frame=2.0,
        ),
        _line(bench="raster_frame", **fields, ms_per_frame=ms * 1.2),
        _line(bench="devkit_frame", **fields, speedup=speedup, target_speedup=20, **devkit),
        _line(
            bench="extract",
            **fields,
            samples=samples,
            boxes=samples * 43,
            seconds=samples / 150,
            peak_rss_mb=300.4,
        ),
        _line(bench="devkit_table_load", **fields, load_s=0.21),
    ]


def test_bench_report_rows_per_source(pipelines, tmp_path):
    _, _, bench_report = pipelines
    synthetic = {"source": "synthetic"}
    real_vertices = {"boston-seaport": 19_429, "singapore-onenorth": 13_293}
    lines = [
        _line(bench="machine", cpu="Test CPU", logical_cpus=2, usable_cpus=2),
        *_source_lines(synthetic, 50.2, 4.217, {"boston-seaport": 19_200}, 1600),
        *_source_lines(REAL, 16.1, 3.714, real_vertices, 323, speedup_amortized=23.6),
        _line(bench="camera_cache", **REAL, skipped="no camera images"),
        _line(
            bench="model_k_scaling",
            precision="fp32",
            K=[1, 24],
            size="tiny",
            batch=1,
            device="cpu",
            target=1.05,
            forward_ratio=1.0471,
            world_ratio=0.9973,
        ),
    ]
    jsonl = tmp_path / "bench.jsonl"
    jsonl.write_text("\n".join(lines) + "\n")
    [run] = bench_report.read_runs([jsonl])
    parsed = [json.loads(t) for t in lines]
    by = {(ln.get("source"), ln["bench"]): ln for ln in parsed}
    real = bench_report.Source("real", "nuscenes_mini_real", "v1.0-mini")
    assert run.sourced and run.sources() == [bench_report.SYNTHETIC, real]
    # a skipped line is no figure; model lines belong to no source
    assert "camera_cache" not in run.figures(real)
    assert list(run.figures(None)) == ["model_k_scaling:fp32"]
    assert run.figures(real)["extract_town"] == by[("real", "extract")]

    rows = {
        figure: (measured, target) for figure, measured, target in bench_report.table_rows([run])
    }
    label = "real `nuscenes_mini_real` v1.0-mini"
    for source, name in (("synthetic", "synthetic town"), ("real", label)):
        s = by[(source, "raster_sample")]
        maps = len(s["map_vertices_per_location"])
        figure = (
            f"{name}: DRF + map layers per frame, 128 x 128, {s['actors_per_frame']:.0f} "
            f"actors/frame, {s['map_vertices']:,d} map vertices"
            + (f" in {maps} maps" if maps > 1 else "")
        )
        assert rows[figure][0].startswith(f"{s['ms_per_frame_amortized']:.2f} ms amortized")
        d = by[(source, "devkit_frame")]
        devkit = f"{name}: vs devkit `get_map_mask` (8 layers) + cv2 boxes, same frames"
        measured = f"{d['speedup']:.0f}x faster"
        if "speedup_amortized" in d:  # only the real lines have it: older runs lack it
            measured += (
                f" than a lone frame, {d['speedup_amortized']:.0f}x than a frame of a sample"
            )
        assert rows[devkit] == (measured, ">= 20x")
        e = by[(source, "extract")]
        extraction = f"{name}: extraction of {e['samples']:,d} {source} samples"
        assert rows[f"{extraction} ({e['boxes'] / 1000:.0f} k boxes)"][0].startswith(
            f"{e['seconds']:.1f} s, {e['peak_rss_mb']:.0f} MB peak"
        )
    # one row of the network benchmark, and it names no source
    assert sum(f.startswith("network K") for f in rows) == 1

    # missing figures per source: the real source's labels, the synthetic town's too
    gone = bench_report.missing(run)
    assert (real, "labels") in gone and (bench_report.SYNTHETIC, "labels") in gone
    assert (real, "raster_sample") not in gone and (None, "model_k_scaling:bf16") in gone
    text = " ".join(bench_report.report([run], "CMD").split())
    assert "no line for `model_k_scaling` (bf16); no synthetic town line for `labels`" in text
    assert f"no {label} line for `labels`" in text
    assert f'"{label}" is the reference nuScenes v1.0-mini dataroot' in text

    # a run naming only the synthetic source lacks the whole real source
    synthetic_only = [t for t in lines if '"real"' not in t]
    jsonl.write_text("\n".join(synthetic_only) + "\n")
    [run] = bench_report.read_runs([jsonl])
    assert bench_report.expected_sources(run) == [bench_report.SYNTHETIC, bench_report.REAL]
    text = " ".join(bench_report.report([run], "CMD").split())
    assert "no line of the real source" in text
    # its rows name no source when the synthetic town is the only one in the table
    assert all(not f.startswith("synthetic town") for f, _, _ in bench_report.table_rows([run]))

    # lines without "source" (before lines named it) are synthetic, and their run expects no
    # real figure
    legacy = [t.replace('"source": "synthetic", ', "") for t in synthetic_only]
    jsonl.write_text("\n".join(legacy) + "\n")
    [run] = bench_report.read_runs([jsonl])
    assert not run.sourced and run.sources() == [bench_report.SYNTHETIC]
    assert {s for s, _ in bench_report.missing(run)} == {bench_report.SYNTHETIC, None}
    assert run.figures()["devkit_frame"] == json.loads(legacy[3])
    text = " ".join(bench_report.report([run], "CMD").split())
    assert "real" not in text
    # one list in `EXPECTED` order, as before lines named their source
    names = [n for n in bench_report.EXPECTED if n not in run.figures() | run.figures(None)]
    assert f"It has no line for {', '.join(map(bench_report._figure_name, names))}." in text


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


def test_every_generated_block_is_known_and_current(pipelines):
    """The blocks of every page are those of a generator, each current; the README holds the
    client example (run by tests/test_docs.py) and the PDM-score tables."""
    readme_tables, readme_arrays, bench_report = pipelines
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    found = {
        (page.relative_to(ROOT).as_posix(), name)
        for page in pages
        for name in re.findall(r"<!-- ([\w-]+):begin -->", page.read_text())
    }
    assert found == {
        (readme_arrays.PAGE, readme_arrays.BLOCK),
        (bench_report.PAGE, bench_report.BLOCK),
        ("README.md", "client-example"),
        ("README.md", "pdms-tables"),
    }
    for command in (
        ["readme_arrays.py", "--check", readme_arrays.PAGE],
        ["bench_report.py", str(BENCH), "--check", bench_report.PAGE],
        ["pdms_report.py", "render", *map(str, PDMS_RESULTS), "--check", "README.md"],
    ):
        done = subprocess.run(
            [sys.executable, str(ROOT / "pipelines" / command[0]), *command[1:]],
            cwd=ROOT,
            capture_output=True,
            text=True,
        )
        assert done.returncode == 0, done.stdout + done.stderr


def test_pdms_tables_hold_every_planner_of_both_sources(pipelines):
    import pdms_report

    results = [json.loads(p.read_text()) for p in PDMS_RESULTS]
    assert sorted(r["source"] for r in results) == sorted(pdms_report.SOURCES)
    for r in results:
        planners = [row["planner"] for row in r["rows"]]
        assert sorted(planners) == sorted(pdms_report.ORDER) == sorted(r["pdms"])
        assert all(row["protocol"] == "vad" for row in r["rows"])
        assert all(p["n_samples"] == r["pdms"]["gt"]["n_samples"] for p in r["pdms"].values())
    text = pdms_report.render(results)
    assert text.count("| planner | L2 avg (m) |") == 2
    assert all(f"| {name} |" in text for name in pdms_report.ORDER)
