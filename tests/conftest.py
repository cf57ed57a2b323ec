"""Shared fixtures: the real nuScenes mini dataroot and its canonical logs, the Argoverse 2 root
and its logs and cache, the synthetic town."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

# One torch (OpenMP) thread per test process and per subprocess it starts: `make test` runs two
# pytest workers on two cores, and OpenMP threads that spin-wait for a busy core make a tiny model's
# forward passes several times slower than one thread does. An explicit setting wins.
os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "pipelines"))  # reference_data: one rule for tests and benchmarks
from reference_data import AV2, NUSCENES_MINI  # noqa: E402

REAL_MINI = NUSCENES_MINI.find()
"""A real nuScenes v1.0-mini dataroot: ``RISKWORLD_REAL_MINI``, else the reference dataroot in
``../shared/data`` beside the checkout, else None (the real-data tests are skipped). Third-party
data is read from where it lives, never copied into the repository."""
AV2_ROOT = AV2.find()
"""An Argoverse 2 sensor root: ``RISKWORLD_AV2_ROOT``, else ``../shared/data/av2`` beside the
checkout (one val log), else None (the AV2 tests are skipped)."""
REAL_DATA_FIXTURES = ("real_mini", "av2_root")
"""The fixtures of third-party data: a test that requests one is marked real_data."""
SPECS = ROOT / "cache_specs"


def once_per_run(
    tmp_path_factory,
    name: str,
    make: Callable[[Path], Any],
    encode: Callable[[Any], Any] = str,
    decode: Callable[[Any], Any] = Path,
) -> Any:
    """``make(folder)`` of a session fixture, run once per test run, in a new folder.

    Under pytest-xdist (`make test` runs two workers) every worker has a session of its own, so
    session scope alone would build an expensive fixture in each of them. Here the first worker to
    ask builds it into a folder of the run that all workers share, under a lock, and records
    ``encode(result)`` as JSON; the others wait for the lock and return ``decode`` of the record.
    Without xdist it is an ordinary session fixture in the session's own temporary folder."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return make(tmp_path_factory.mktemp(name))
    # the folder of the run's temporary folders, one per worker (a --basetemp outlives the run:
    # the names hold the run's id)
    shared = tmp_path_factory.getbasetemp().parent
    folder = shared / f"{name}-{os.environ['PYTEST_XDIST_TESTRUNUID']}"
    record = folder.with_suffix(".json")
    with open(folder.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not record.exists():
            shutil.rmtree(folder, ignore_errors=True)  # what a worker that failed here left
            folder.mkdir()
            record.write_text(json.dumps(encode(make(folder))))
    return decode(json.loads(record.read_text()))


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects
def pytest_collection_modifyitems(items) -> None:
    """Every test that requests the real mini dataroot or the AV2 root (`REAL_DATA_FIXTURES`),
    directly or through another fixture, is marked real_data (tests that choose it by parameter
    mark that parameter themselves)."""
    for item in items:
        if set(REAL_DATA_FIXTURES) & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.real_data)


@pytest.fixture(scope="session")
def real_mini() -> Path:
    """The real v1.0-mini dataroot (`REAL_MINI`); the test is skipped when there is none, and
    fails when ``RISKWORLD_REAL_MINI`` names a folder that is not one."""
    if REAL_MINI is None:
        pytest.skip(NUSCENES_MINI.missing)
    missing = [
        p
        for p in (REAL_MINI / "v1.0-mini" / "scene.json", REAL_MINI / "maps" / "expansion")
        if not p.exists()
    ]
    assert not missing, (
        f"{REAL_MINI} is not a nuScenes v1.0-mini dataroot: {', '.join(map(str, missing))} "
        f"missing ({NUSCENES_MINI.env}={os.environ.get(NUSCENES_MINI.env, '')!r})"
    )
    return REAL_MINI


@pytest.fixture(scope="session")
def real_nusc(real_mini):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version="v1.0-mini", dataroot=str(real_mini), verbose=False)


@pytest.fixture(scope="session")
def real_logs_dir(real_mini, tmp_path_factory) -> Path:
    from riskprep.sources.nuscenes import NuScenesSource

    def extract(out: Path) -> Path:
        NuScenesSource(real_mini, "v1.0-mini").extract(out, progress=False)
        return out

    return once_per_run(tmp_path_factory, "real_logs", extract)


@pytest.fixture(scope="session")
def real_logs(real_logs_dir):
    from riskprep.sources import open_logs

    return open_logs(real_logs_dir)


@pytest.fixture(scope="session")
def toy_logs_dir(tmp_path_factory) -> Path:
    """Hand-built canonical logs (tests/toylogs.py): 5 scenes, 84 samples, no devkit."""
    from toylogs import default_scenes, write_toy_logs

    # once per run: every worker resumes builds from the very files `built` was built from
    return once_per_run(
        tmp_path_factory, "toy_logs", lambda out: write_toy_logs(out, default_scenes())
    )


@pytest.fixture(scope="session")
def toy(toy_logs_dir):
    from riskprep.sources import open_logs

    return open_logs(toy_logs_dir)


@pytest.fixture(scope="session")
def synth_dataroot(tmp_path_factory) -> tuple[Path, dict]:
    """The default synthetic town (8 scenes, density 0.5, v1.0-trainval) and its summary."""
    from riskprep.synthetic import SynthConfig, write_dataroot

    return once_per_run(
        tmp_path_factory,
        "synth",
        lambda root: (root, write_dataroot(root, SynthConfig())),
        encode=lambda value: [str(value[0]), value[1]],
        decode=lambda value: (Path(value[0]), value[1]),
    )


@pytest.fixture(scope="session")
def synth_nusc(synth_dataroot):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version="v1.0-trainval", dataroot=str(synth_dataroot[0]), verbose=False)


@pytest.fixture(scope="session")
def synth_logs_dir(synth_dataroot, tmp_path_factory) -> Path:
    from riskprep.sources.nuscenes import NuScenesSource

    def extract(out: Path) -> Path:
        NuScenesSource(synth_dataroot[0], "v1.0-trainval").extract(out, progress=False)
        return out

    return once_per_run(tmp_path_factory, "synth_logs", extract)


@pytest.fixture(scope="session")
def synth_logs(synth_logs_dir):
    from riskprep.sources import open_logs

    return open_logs(synth_logs_dir)


def _logs_cache(tmp_path_factory, name: str, logs: Path) -> str:
    """The mini-spec cache of canonical logs, built once per run (one worker)."""
    from riskprep.build import build_cache

    return once_per_run(
        tmp_path_factory,
        name,
        lambda out: build_cache(build_request(SPECS / "mini.toml", logs, out, workers=1)).cache,
        encode=str,
        decode=str,
    )


@pytest.fixture(scope="session")
def toy_cache(toy_logs_dir, tmp_path_factory) -> str:
    """A risk cache of the toy logs at the mini spec (84 samples: train 60, val 24), built once."""
    return _logs_cache(tmp_path_factory, "toy_cache", toy_logs_dir)


@pytest.fixture(scope="session")
def synth_cache(synth_logs_dir, tmp_path_factory) -> str:
    """The mini cache of the default synthetic town (its canonical logs), built once."""
    return _logs_cache(tmp_path_factory, "synth_cache", synth_logs_dir)


@pytest.fixture(scope="session")
def real_cache(real_logs_dir, tmp_path_factory) -> str:
    """The mini cache of the real reference dataroot's logs (its 8 mini_train scenes), built
    once."""
    return _logs_cache(tmp_path_factory, "real_cache", real_logs_dir)


@pytest.fixture(scope="session")
def av2_root() -> Path:
    """The Argoverse 2 sensor root (`AV2_ROOT`); the test is skipped when there is none, and fails
    when ``RISKWORLD_AV2_ROOT`` names a folder without ``sensor/``."""
    if AV2_ROOT is None:
        pytest.skip(AV2.missing)
    assert (AV2_ROOT / "sensor").is_dir(), (
        f"{AV2_ROOT} is not an Argoverse 2 sensor root: no sensor/ folder "
        f"({AV2.env}={os.environ.get(AV2.env, '')!r})"
    )
    return AV2_ROOT


@pytest.fixture(scope="session")
def av2_logs(av2_logs_dir):
    from riskprep.sources import open_logs

    return open_logs(av2_logs_dir)


@pytest.fixture(scope="session")
def av2_logs_dir(av2_root, tmp_path_factory) -> Path:
    """The canonical logs of every split folder of the AV2 root, extracted once per run."""
    from riskprep.sources.av2 import AV2Source

    def extract(out: Path) -> Path:
        AV2Source(av2_root).extract(out, progress=False)
        return out

    return once_per_run(tmp_path_factory, "av2_logs", extract)


@pytest.fixture(scope="session")
def av2_cache(av2_logs_dir, toy_logs_dir, tmp_path_factory) -> str:
    """The mini cache of the AV2 logs' val split, built once. The logs hold no train split, so its
    codebook is fitted on the toy logs' train split (another source's train data, as a user of
    the AV2 val logs passes with ``--codebook``)."""
    from riskprep.build import build_cache
    from riskprep.codebook import fit_codebook, save_codebook
    from riskprep.sources import open_logs
    from riskprep.spec import load_spec

    def build(out: Path) -> str:
        spec = SPECS / "mini.toml"
        codebook = fit_codebook(open_logs(toy_logs_dir), load_spec(spec))
        path = save_codebook(codebook, out / "toy_codebook.json")
        request = build_request(spec, av2_logs_dir, out, workers=1, splits=("val",), codebook=path)
        return build_cache(request).cache

    return once_per_run(tmp_path_factory, "av2_cache", build, encode=str, decode=str)


CAMERA_SIZE = (192, 64)
"""Image size of the camera model tests (a small model input; multiples of 32)."""


@pytest.fixture(scope="session")
def camera_cache(tmp_path_factory) -> tuple[Path, str]:
    """A 4-scene synthetic town with cameras rendered at 192 x 108 and its mini cache (160
    samples: 3 train scenes, 1 val): (dataroot, cache)."""
    from riskprep.build import BuildRequest, build_cache
    from riskprep.synthetic import SynthConfig, write_dataroot

    def build(out: Path) -> list[str]:
        config = SynthConfig(scenes=4, density=0.4, cameras=True, camera_size=(192, 108))
        write_dataroot(out / "synth", config)
        cache = build_cache(
            BuildRequest(
                spec_path=SPECS / "mini.toml",
                dataroot=out / "synth",
                version=config.version,
                out=str(out),
                workers=1,
                progress=False,
            )
        ).cache
        return [str(out / "synth"), cache]

    return tuple(
        once_per_run(
            tmp_path_factory,
            "camera_cache",
            build,
            encode=list,
            decode=lambda v: (Path(v[0]), v[1]),
        )
    )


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

    def write(folder: Path) -> Path:
        (folder / "tiny4.toml").write_text(SHARD4.format(base=SPECS / "mini.toml"))
        return folder / "tiny4.toml"

    # once per run: every worker resumes builds from the very files `built` was built from
    return once_per_run(tmp_path_factory, "spec", write)


@pytest.fixture(scope="session")
def built(spec4, toy_logs_dir, tmp_path_factory):
    """A clean build of the toy logs at `spec4` (2 workers): the reference bytes of fault tests."""
    from riskprep.build import BuildSummary, build_cache

    return once_per_run(
        tmp_path_factory,
        "cache_a",
        lambda out: build_cache(build_request(spec4, toy_logs_dir, out, workers=2)),
        encode=dataclasses.asdict,
        decode=lambda fields: BuildSummary(**fields),
    )
