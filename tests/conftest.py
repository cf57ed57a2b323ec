"""Shared fixtures: the real nuScenes mini dataroot and its canonical logs, the synthetic town."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL_MINI = Path(
    os.environ.get("RISKWORLD_REAL_MINI", ROOT / "tests" / "data" / "nuscenes_mini_real")
)
"""Real nuScenes v1.0-mini scenes (its README says what is exact); ``RISKWORLD_REAL_MINI``
overrides."""
SPECS = ROOT / "cache_specs"


@pytest.fixture(scope="session")
def real_mini() -> Path:
    """The real v1.0-mini dataroot (mini_train scenes), in the repository."""
    assert (REAL_MINI / "v1.0-mini" / "scene.json").exists(), (
        f"real mini dataroot missing at {REAL_MINI}"
    )
    return REAL_MINI


@pytest.fixture(scope="session")
def real_nusc(real_mini):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version="v1.0-mini", dataroot=str(real_mini), verbose=False)


@pytest.fixture(scope="session")
def real_logs_dir(real_mini, tmp_path_factory) -> Path:
    from riskprep.sources.nuscenes import NuScenesSource

    out = tmp_path_factory.mktemp("real_logs")
    NuScenesSource(real_mini, "v1.0-mini").extract(out, progress=False)
    return out


@pytest.fixture(scope="session")
def real_logs(real_logs_dir):
    from riskprep.sources import open_logs

    return open_logs(real_logs_dir)


@pytest.fixture(scope="session")
def toy_logs_dir(tmp_path_factory) -> Path:
    """Hand-built canonical logs (tests/toylogs.py): 5 scenes, 84 samples, no devkit."""
    from toylogs import default_scenes, write_toy_logs

    return write_toy_logs(tmp_path_factory.mktemp("toy_logs"), default_scenes())


@pytest.fixture(scope="session")
def toy(toy_logs_dir):
    from riskprep.sources import open_logs

    return open_logs(toy_logs_dir)


@pytest.fixture(scope="session")
def synth_dataroot(tmp_path_factory) -> tuple[Path, dict]:
    """The default synthetic town (8 scenes, density 0.5, v1.0-trainval) and its summary."""
    from riskprep.synthetic import SynthConfig, write_dataroot

    root = tmp_path_factory.mktemp("synth")
    return root, write_dataroot(root, SynthConfig())


@pytest.fixture(scope="session")
def synth_nusc(synth_dataroot):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version="v1.0-trainval", dataroot=str(synth_dataroot[0]), verbose=False)


@pytest.fixture(scope="session")
def synth_logs_dir(synth_dataroot, tmp_path_factory) -> Path:
    from riskprep.sources.nuscenes import NuScenesSource

    out = tmp_path_factory.mktemp("synth_logs")
    NuScenesSource(synth_dataroot[0], "v1.0-trainval").extract(out, progress=False)
    return out


@pytest.fixture(scope="session")
def synth_logs(synth_logs_dir):
    from riskprep.sources import open_logs

    return open_logs(synth_logs_dir)


@pytest.fixture(scope="session")
def toy_cache(toy_logs_dir, tmp_path_factory) -> str:
    """A risk cache of the toy logs at the mini spec (84 samples: train 60, val 24), built once."""
    from riskprep.build import BuildRequest, build_cache

    out = tmp_path_factory.mktemp("toy_cache")
    summary = build_cache(
        BuildRequest(
            spec_path=SPECS / "mini.toml",
            dataroot=None,
            version="toy",
            out=str(out),
            logs=toy_logs_dir,
            workers=1,
            progress=False,
        )
    )
    return summary.cache


SHARD4 = 'inherit = "{base}"\nname = "tiny4"\n[store]\nshard_size = 4\n'


def build_request(spec, logs, out, **kw):
    """A quiet `BuildRequest` of canonical logs (no dataroot)."""
    from riskprep.build import BuildRequest

    return BuildRequest(
        spec_path=spec, dataroot=None, version="toy", out=str(out), logs=logs, progress=False, **kw
    )


def hostile_pickle(marker: Path) -> bytes:
    """Protocol-0 pickle bytes, written by hand (no pickle module), that would run
    ``touch marker`` through os.system if anything ever unpickled them."""
    return b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR."


def shard_digests(cache_dir: str) -> dict[str, str]:
    """Relative shard path -> sha256, from a finished cache's manifest."""
    import json

    m = json.loads((Path(cache_dir) / "manifest.json").read_text())
    return {rel: d for s in m["shards"].values() for rel, d in s["files"].items()}


@pytest.fixture(scope="session")
def spec4(tmp_path_factory) -> Path:
    """The mini spec with 4-sample shards: the 84 toy samples make 21 units."""
    path = tmp_path_factory.mktemp("spec") / "tiny4.toml"
    path.write_text(SHARD4.format(base=SPECS / "mini.toml"))
    return path


@pytest.fixture(scope="session")
def built(spec4, toy_logs_dir, tmp_path_factory):
    """A clean build of the toy logs at `spec4` (2 workers): the reference bytes of fault tests."""
    from riskprep.build import build_cache

    return build_cache(
        build_request(spec4, toy_logs_dir, tmp_path_factory.mktemp("cache_a"), workers=2)
    )
