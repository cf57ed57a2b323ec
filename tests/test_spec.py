"""Cache spec: strict loading, inheritance, canonical hashing."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from riskprep.spec import (
    SCHEMA_VERSION,
    CacheSpec,
    SpecError,
    load_spec,
    spec_from_dict,
    spec_hash,
)
from riskprep.versions import CONTENT_VERSION, EXTRACTOR_VERSION, cache_key

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "cache_specs" / "nuscenes_drf.toml"
MINI = ROOT / "cache_specs" / "mini.toml"


def test_paper_spec_equals_documented_defaults():
    spec = load_spec(PAPER)
    assert spec == CacheSpec()
    assert (spec.grid.height, spec.grid.width) == (128, 128)
    assert (spec.time.history, spec.time.future, spec.candidates.count) == (4, 6, 12)


def test_mini_inherits_and_overrides():
    mini = load_spec(MINI)
    assert mini.name == "mini"
    assert mini.grid.resolution == 1.0 and (mini.grid.height, mini.grid.width) == (64, 64)
    assert mini.motion == CacheSpec().motion  # inherited unchanged
    assert mini.hash12 != load_spec(PAPER).hash12


def test_round_trip_through_plain_data():
    spec = load_spec(MINI)
    again = spec_from_dict(json.loads(json.dumps(spec.to_dict())))
    assert again == spec and again.hash12 == spec.hash12


def test_hash_is_sha256_of_canonical_json_and_the_content_versions():
    spec = CacheSpec()
    payload = json.dumps(
        {"schema_version": SCHEMA_VERSION, "spec": spec.to_dict()},
        sort_keys=True,
        separators=(",", ":"),
    )
    digest = hashlib.sha256(payload.encode()).hexdigest()
    assert spec_hash(spec) == digest
    key = json.dumps(
        {
            "content_version": CONTENT_VERSION,
            "extractor_version": EXTRACTOR_VERSION,
            "spec_hash": digest,
        },
        sort_keys=True,
        separators=(",", ":"),
    )
    assert spec.hash12 == hashlib.sha256(key.encode()).hexdigest()[:12]
    assert spec.cache_dirname == f"nuscenes_drf-{spec.hash12}"
    # a content-changing code change (a bumped version) gives another cache folder
    assert (
        len(
            {
                cache_key(digest),
                cache_key(digest, CONTENT_VERSION + 1),
                cache_key(digest, CONTENT_VERSION, EXTRACTOR_VERSION + 1),
            }
        )
        == 3
    )


def test_hash_stable_across_processes():
    code = f"from riskprep.spec import load_spec; print(load_spec({str(PAPER)!r}).hash12)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert out.stdout.strip() == load_spec(PAPER).hash12


def test_hash_ignores_key_order(tmp_path):
    lines = PAPER.read_text().splitlines()
    # Reverse the order of the tables (each table keeps its keys) and the keys of [grid].
    header, tables, current = [], [], None
    for line in lines:
        if line.startswith("["):
            current = [line]
            tables.append(current)
        elif current is None:
            header.append(line)
        else:
            current.append(line)
    grid = next(t for t in tables if t[0].startswith("[grid]"))
    grid[1:] = [ln for ln in reversed(grid[1:]) if ln.strip()]
    shuffled = "\n".join(header + [ln for t in reversed(tables) for ln in t]) + "\n"
    path = tmp_path / "shuffled.toml"
    path.write_text(shuffled)
    assert load_spec(path).hash12 == load_spec(PAPER).hash12


def test_hash_changes_with_any_parameter(tmp_path):
    path = tmp_path / "changed.toml"
    path.write_text(f'inherit = "{PAPER}"\n[motion]\neps = 2e-3\n')
    assert load_spec(path).hash12 != load_spec(PAPER).hash12


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(f'inherit = "{PAPER}"\n' + text)
    return path


def test_unknown_key_names_key_and_file(tmp_path):
    path = _write(tmp_path, "[grid]\nresolutoin = 0.25\n")
    with pytest.raises(SpecError, match=r"spec\.toml: unknown key 'grid\.resolutoin'"):
        load_spec(path)


def test_unknown_nested_key(tmp_path):
    path = _write(
        tmp_path,
        "[static]\nroad_edge = { amplitude = 1.0, sigma = 1.0, truncation = 3.0, x = 1 }\n",
    )
    with pytest.raises(SpecError, match=r"unknown key 'static\.road_edge\.x'"):
        load_spec(path)


def test_missing_key_names_key_and_file(tmp_path):
    text = PAPER.read_text().replace("zstd_level = 3\n", "")
    path = tmp_path / "incomplete.toml"
    path.write_text(text)
    with pytest.raises(SpecError, match=r"incomplete\.toml: missing key 'store\.zstd_level'"):
        load_spec(path)


def test_wrong_type_is_an_error(tmp_path):
    path = _write(tmp_path, '[time]\nhistory = "four"\n')
    with pytest.raises(SpecError, match=r"key 'time\.history' must be an integer"):
        load_spec(path)


def test_invalid_values_are_errors(tmp_path):
    with pytest.raises(SpecError, match="multiple of grid.resolution"):
        load_spec(_write(tmp_path, "[grid]\nresolution = 0.7\n"))
    with pytest.raises(SpecError, match="candidates.count = 12"):
        load_spec(_write(tmp_path, "[candidates]\nslow_factors = [0.5]\n"))
    with pytest.raises(
        SpecError, match=r"key 'channels\.risk\[1\]' must be one of static_map, .*got 'speed'"
    ):
        load_spec(_write(tmp_path, '[channels]\nrisk = ["static_map", "speed"]\n'))
    with pytest.raises(SpecError, match=r"key 'channels\.map\[0\]' must be one of drivable_area"):
        load_spec(_write(tmp_path, "[channels]\nmap = [3]\n"))
    with pytest.raises(SpecError, match="in the order"):
        load_spec(
            _write(tmp_path, '[channels]\nrisk = ["occupancy", "static_map"]\nrisk_future = []\n')
        )


def test_inherit_cycle_is_an_error(tmp_path):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text('inherit = "b.toml"\n')
    b.write_text('inherit = "a.toml"\n')
    with pytest.raises(SpecError, match="inherit cycle"):
        load_spec(a)
