"""Faults injected into builds and reads, with real files, filesystems and processes.

Disk full (a size-limited tmpfs, or /dev/full where this user cannot mount), a read-only or
unusable output root, an unwritable NUMBA_CACHE_DIR, SIGTERM and Ctrl-C during a build, SIGKILL
during an atomic write, corrupted shards, index and manifest, broken checkpoints. Each ends in an
error that names the file (one line from the CLIs), nothing partial recorded, and a rerun that
resumes to the bytes of a clean build (`built`, in conftest).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from conftest import ROOT, build_request, hostile_pickle, shard_digests
from toylogs import default_scenes, write_toy_logs

from riskprep import RiskCache
from riskprep.build import build_cache
from riskprep.errors import CacheError, CheckpointError, LogsError
from riskprep.store.layout import LOCK, UNITS
from riskprep.store.reader import first_bad_file

# every test starts processes, builds caches or fills a disk
pytestmark = pytest.mark.slow

RISKPREP = [sys.executable, "-c", "import sys; from riskprep.cli import main; sys.exit(main())"]
RISKWORLD = [
    sys.executable,
    "-c",
    "import sys; from riskworld_model.cli import main; sys.exit(main())",
]


def _cli(
    cmd: list[str], *args: str, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*cmd, *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
        env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
    )


def _build(spec: Path, logs: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    """``riskprep build`` of ``spec`` from canonical ``logs`` into ``out`` in a fresh process."""
    return _cli(
        RISKPREP, "build", "--spec", str(spec), "--logs", str(logs), "--out", str(out), *extra
    )


def _one_error_line(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """The single stderr line of a failed command; it must hold every needle."""
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-2000:])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def _mount_tmpfs(path: Path, size: str, *options: str) -> bool:
    """Mount a tmpfs of ``size`` at ``path``; False where this user may not mount (or has no
    mount)."""
    path.mkdir(parents=True, exist_ok=True)
    if shutil.which("mount") is None:
        return False
    opts = ",".join((f"size={size}", *options))
    return (
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True
        ).returncode
        == 0
    )


def _remount(path: Path, *options: str) -> None:
    subprocess.run(
        ["mount", "-o", ",".join(("remount", *options)), str(path)], check=True, capture_output=True
    )


@contextlib.contextmanager
def _tmpfs(path: Path, size: str, *options: str):
    mounted = _mount_tmpfs(path, size, *options)
    try:
        yield mounted
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _recorded_units_verify(cache_dir: Path) -> set[int]:
    """Shards with a unit record; every recorded unit's files match their sha256."""
    shards = set()
    for path in (cache_dir / UNITS).glob("*.json"):
        record = json.loads(path.read_text())
        assert first_bad_file(_local_fs(), str(cache_dir), record["files"]) is None, path
        shards.add(record["shard"])
    return shards


def _local_fs():
    import fsspec

    return fsspec.filesystem("file")


def _assert_same_cache(cache_dir: str, reference: str) -> None:
    assert shard_digests(cache_dir) == shard_digests(reference)
    for name in ("index.parquet", "codebook.json", "manifest.json"):
        assert (Path(cache_dir) / name).read_bytes() == (Path(reference) / name).read_bytes(), name
    RiskCache(cache_dir).verify()


# ------------------------------------------------------------------------------------ disk full


def test_disk_full_names_the_shard_records_nothing_partial_and_a_rerun_resumes(
    built, spec4, toy_logs_dir, tmp_path
):
    disk = tmp_path / "disk"
    name = Path(built.cache).name
    with _tmpfs(disk, "600k") as mounted:
        # no mount rights: one shard file is a link to /dev/full, which fails every write
        if not mounted:
            victim = disk / name / "arrays.zarr" / "occ" / "c" / "5" / "0" / "0" / "0"
            victim.parent.mkdir(parents=True)
            victim.symlink_to("/dev/full")
        proc = _build(spec4, toy_logs_dir, disk, "--workers", "1", "--no-progress")
        line = _one_error_line(proc, "No space left on device", f"{disk / name}: shard ")
        failed = int(line.split(": shard ")[1].split()[0])
        done = _recorded_units_verify(disk / name)
        assert failed not in done and len(done) < 21
        assert not (disk / name / "manifest.json").exists() and not (disk / name / LOCK).exists()
        if mounted:
            _remount(disk, "size=20m")  # space returns
        else:
            victim.unlink()
        resumed = build_cache(build_request(spec4, toy_logs_dir, disk, workers=1))
        assert resumed.skipped == len(done) and resumed.built == 21 - len(done)
        _assert_same_cache(resumed.cache, built.cache)


# ------------------------------------------------------------------- unusable roots and folders


def test_read_only_or_unusable_output_root_is_one_line(spec4, toy_logs_dir, tmp_path):
    ro = tmp_path / "ro"
    with _tmpfs(ro, "1m", "ro") as mounted:
        if mounted:
            reason = "Read-only file system"
        elif os.geteuid() != 0:
            ro.chmod(0o555)
            reason = "Permission denied"
        else:
            # root without mount rights: permissions do not stop root, a regular file in the path
            # does
            ro.rmdir()
            ro.write_text("not a folder")
            reason = "Not a directory"
        proc = _build(spec4, toy_logs_dir, ro / "out", "--no-progress")
        _one_error_line(proc, f"output root {ro / 'out'}", reason)
        with pytest.raises(
            LogsError, match=f"{ro / 'logs'}: could not write the canonical logs .*{reason}"
        ):
            # what `riskprep extract` writes, through write_logs
            write_toy_logs(ro / "logs", default_scenes())
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    proc = _build(spec4, toy_logs_dir, a_file / "out", "--no-progress")
    _one_error_line(proc, f"output root {a_file / 'out'}", "Not a directory")
    proc = _cli(RISKPREP, "inspect", str(tmp_path / "no_such_cache"))
    _one_error_line(proc, str(tmp_path / "no_such_cache"), "no manifest.json")


def test_unwritable_numba_cache_dir_is_one_line(spec4, tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    proc = _cli(RISKPREP, "spec", str(spec4), env={"NUMBA_CACHE_DIR": str(a_file / "numba")})
    _one_error_line(
        proc, f"NUMBA_CACHE_DIR={a_file / 'numba'}/riskprep-", "is not a writable folder"
    )
    ro = tmp_path / "ro"
    with _tmpfs(ro, "1m", "ro") as mounted:
        if mounted:
            proc = _cli(RISKPREP, "spec", str(spec4), env={"NUMBA_CACHE_DIR": str(ro)})
            _one_error_line(
                proc, f"NUMBA_CACHE_DIR={ro}/riskprep-", "is not a writable folder", "Read-only"
            )


# ------------------------------------------------------------------------------------- signals


@pytest.mark.parametrize("signame, status", [("SIGTERM", 143), ("SIGINT", 130)])
def test_sigterm_and_ctrl_c_stop_the_workers_release_the_lock_and_resume(
    built, spec4, toy_logs_dir, tmp_path, signame, status
):
    name = Path(built.cache).name
    units = tmp_path / name / UNITS
    proc = subprocess.Popen(
        [
            *RISKPREP,
            "build",
            "--spec",
            str(spec4),
            "--logs",
            str(toy_logs_dir),
            "--out",
            str(tmp_path),
            "--workers",
            "2",
            "--no-progress",
        ],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # a Ctrl-C reaches a build started by a shell that ignores SIGINT (a background job does)
        # only if it is not ignored: Python installs its handler only then
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    # the workers are paused once three units are recorded and while the signal arrives, so that
    # the build is surely mid-way (a toy unit takes milliseconds)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(units.glob("[0-9]*.json"))) < 3:
        time.sleep(0.001)
    workers = psutil.Process(proc.pid).children(recursive=True)
    assert workers, "the build runs its units in worker processes"
    for w in workers:
        w.suspend()
    if signame == "SIGINT":  # Ctrl-C: the terminal signals the whole foreground process group
        os.killpg(proc.pid, signal.SIGINT)
    else:  # a service manager or `kill`: the main process only
        proc.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    for w in workers:
        with contextlib.suppress(psutil.NoSuchProcess):
            w.resume()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err[-2000:]
    assert (
        "Traceback" not in err
        and f"riskprep build: {'terminated' if status == 143 else 'interrupted'}; stopped cleanly"
        in err
    )
    _, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive, f"workers still running: {alive}"
    assert not (tmp_path / name / LOCK).exists()
    done = _recorded_units_verify(tmp_path / name)
    assert 3 <= len(done) < 21
    resumed = build_cache(build_request(spec4, toy_logs_dir, tmp_path, workers=1))
    assert resumed.skipped == len(done)
    _assert_same_cache(resumed.cache, built.cache)


WRITER = """
import json, sys
import fsspec
from riskprep.store.writer import write_json_atomic
fs = fsspec.filesystem("file")
print("ready", flush=True)
i = 0
while True:
    i += 1
    write_json_atomic(fs, sys.argv[1], {"i": i, "pad": "x" * 4_000_000})
"""


def test_sigkill_during_an_atomic_manifest_write_leaves_the_old_file_or_the_new_one(tmp_path):
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps({"i": 0, "pad": ""}))
    seen = set()
    for delay in (0.05, 0.1, 0.2, 0.3, 0.45, 0.6):
        proc = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(path)],
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            stdout=subprocess.PIPE,
            text=True,
        )
        # the delays count from when the writer starts writing, not from its start-up (imports
        # take seconds on a loaded machine)
        assert proc.stdout.readline() == "ready\n"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        data = json.loads(path.read_text())  # never torn: always one complete version
        assert data["pad"] in ("", "x" * 4_000_000)
        seen.add(data["i"])
    assert len(seen) > 1  # the writer got through some versions before it was killed


# ------------------------------------------------------------------------------- corrupted data


def _copy(built, tmp_path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(built.cache, copy)
    return copy


def test_every_flipped_bit_of_a_shard_raises_or_reads_the_true_values(built, tmp_path):
    copy = _copy(built, tmp_path)
    cache = RiskCache(copy, fields=("ego_fut",))
    rows = list(cache.shard_rows(20))  # the last, partial shard: chunks and empty index slots
    truth = np.stack([cache[r]["ego_fut"] for r in rows])
    shard = copy / "arrays.zarr" / "ego_fut" / "c" / "20" / "0" / "0"
    data = shard.read_bytes()
    detected = 0
    for i in range(len(data)):
        flipped = bytearray(data)
        flipped[i] ^= 1 << (i % 8)
        shard.write_bytes(bytes(flipped))
        fresh = RiskCache(copy, fields=("ego_fut",))
        try:
            got = np.stack([fresh[r]["ego_fut"] for r in rows])
        except CacheError as exc:
            assert "arrays.zarr/ego_fut/c/20/0/0" in str(exc)
            detected += 1
            continue
        np.testing.assert_array_equal(
            got, truth, err_msg=f"byte {i} flipped: different values read silently"
        )
    shard.write_bytes(data)
    assert detected >= 0.9 * len(data)
    RiskCache(copy).verify()


def test_datasets_raise_on_a_corrupted_shard_never_return_garbage(built, tmp_path):
    import torch

    from riskworld_model.data import RiskCacheDataset, StreamingRiskDataset, collate

    copy = _copy(built, tmp_path)
    shard = copy / "arrays.zarr" / "risk_hist" / "c" / "16" / "0" / "0" / "0" / "0"
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 3] ^= 0x10  # inside a chunk: the index still checks out
    shard.write_bytes(bytes(raw))
    with pytest.raises(
        CacheError, match="shard 16 file arrays.zarr/risk_hist/c/16/0/0/0/0 is corrupted"
    ):
        RiskCache(copy).verify()
    with pytest.raises(
        CacheError, match="risk_hist/c/16/0/0/0/0: shard 16 of 'risk_hist' is corrupted"
    ):
        RiskCacheDataset(copy, fields=("risk_hist",)).__getitems__([64, 65, 66, 67])
    loader = torch.utils.data.DataLoader(
        StreamingRiskDataset(copy, fields=("risk_hist",), shuffle=False),
        batch_size=8,
        num_workers=1,
        collate_fn=collate,
    )
    with pytest.raises(CacheError, match="shard 16 of 'risk_hist' is corrupted"):
        for _ in loader:
            pass


def test_index_manifest_and_metadata_corruption_is_named(built, tmp_path):
    copy = _copy(built, tmp_path)
    index = copy / "index.parquet"
    good = index.read_bytes()
    index.write_bytes(good[: len(good) - 100])
    with pytest.raises(CacheError, match="index.parquet: corrupted or truncated"):
        RiskCache(copy)
    _one_error_line(_cli(RISKPREP, "inspect", str(copy)), "index.parquet: corrupted or truncated")
    index.write_bytes(good[:500] + bytes([good[500] ^ 4]) + good[501:])
    with pytest.raises(CacheError, match="index.parquet: corrupted or truncated"):
        RiskCache(copy)
    index.write_bytes(good)
    manifest = copy / "manifest.json"
    text = manifest.read_text()
    # a plausible hand edit
    manifest.write_text(text.replace('"full_future": ', '"full_future": 1'))
    with pytest.raises(CacheError, match="manifest.json: edited or corrupted"):
        RiskCache(copy)
    manifest.write_text(text[: len(text) // 2])  # torn
    with pytest.raises(CacheError, match="manifest.json: not valid JSON"):
        RiskCache(copy)
    manifest.write_text(text)
    meta = copy / "arrays.zarr" / "occ" / "zarr.json"
    meta.write_text(meta.read_text().replace('"fill_value": 0', '"fill_value": 1'))
    with pytest.raises(CacheError, match="file arrays.zarr/occ/zarr.json is corrupted"):
        RiskCache(copy).verify()


# ------------------------------------------------------------------------------------ checkpoints


@pytest.fixture(scope="module")
def tiny_ckpt(toy_cache, tmp_path_factory) -> Path:
    import torch

    from riskworld_model.checkpoint import cache_identity, config_to_dict, save_checkpoint
    from riskworld_model.config import RiskWorldConfig
    from riskworld_model.model import RiskWorld

    cache = RiskCache(toy_cache)
    torch.manual_seed(0)
    config = RiskWorldConfig.from_spec(cache.spec, "tiny")
    path = tmp_path_factory.mktemp("ckpt") / "model.pt"
    save_checkpoint(
        path,
        {
            "model": RiskWorld(config).state_dict(),
            "config": config_to_dict(config),
            "stage": "none",
            "step": 0,
            "done": {},
            "train": {},
            "cache": cache_identity(cache),
        },
    )
    return path


def test_broken_checkpoints_are_named_and_nothing_is_executed(tiny_ckpt, toy_cache, tmp_path):
    from riskworld_model.checkpoint import load_model

    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(tiny_ckpt.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="truncated.pt: not a readable RiskWorld checkpoint"):
        load_model(truncated)
    marker = tmp_path / "pwned"
    hostile = tmp_path / "hostile.pt"
    hostile.write_bytes(hostile_pickle(marker))
    with pytest.raises(CheckpointError, match="hostile.pt: not a readable RiskWorld checkpoint"):
        load_model(hostile)
    proc = _cli(RISKWORLD, "eval", "--cache", toy_cache, "--ckpt", str(hostile), "--no-ablations")
    _one_error_line(proc, "hostile.pt: not a readable RiskWorld checkpoint")
    assert not marker.exists()
    text = tmp_path / "notes.pt"
    text.write_text("just some text")
    with pytest.raises(CheckpointError, match="notes.pt"):
        load_model(text)


def test_checkpoints_of_another_model_are_named(tiny_ckpt, toy_cache, tmp_path):
    import torch

    from riskprep.spec import CacheSpec
    from riskworld_model.checkpoint import config_to_dict, load_model, save_checkpoint
    from riskworld_model.config import RiskWorldConfig
    from riskworld_model.model import RiskWorld

    ckpt = torch.load(tiny_ckpt, weights_only=True)
    # a 128 x 128 grid; the toy cache has 64 x 64
    paper_grid = RiskWorldConfig.from_spec(CacheSpec(), "tiny")
    other = tmp_path / "paper_grid.pt"
    save_checkpoint(
        other,
        {**ckpt, "model": RiskWorld(paper_grid).state_dict(), "config": config_to_dict(paper_grid)},
    )
    proc = _cli(RISKWORLD, "eval", "--cache", toy_cache, "--ckpt", str(other), "--no-ablations")
    _one_error_line(
        proc, "paper_grid.pt: the model does not read", "grid_height: model 128, cache 64"
    )
    wider = RiskWorldConfig.from_spec(RiskCache(toy_cache).spec, "paper")
    mixed = tmp_path / "mixed.pt"  # tiny config, weights of the paper size
    save_checkpoint(mixed, {**ckpt, "model": RiskWorld(wider).state_dict()})
    with pytest.raises(CheckpointError, match="mixed.pt: the weights do not fit the model config"):
        load_model(mixed)
    no_config = tmp_path / "no_config.pt"
    save_checkpoint(no_config, {"model": ckpt["model"]})
    with pytest.raises(CheckpointError, match="no_config.pt: not a RiskWorld checkpoint"):
        load_model(no_config)


ARROW_THREADS = """
import os, sys
import numpy as np, torch  # torch loaded is the condition under which Arrow's pool aborts at exit
from riskprep import RiskCache
from riskprep.predictions import read_predictions, write_predictions
from riskprep.sources import open_logs

def threads():
    return len(os.listdir("/proc/self/task"))

before = threads()
cache = RiskCache(sys.argv[1])
logs = open_logs(sys.argv[2])
maps = [logs.map_table(loc).num_rows for loc in logs.locations]
path = write_predictions(sys.argv[3], {t: np.zeros((6, 2)) for t in cache.columns["token"][:3]})
read = read_predictions(path)
print(before, threads(), cache.index.num_rows, logs.samples.num_rows, sum(maps), len(read))
"""


def test_reading_parquet_starts_no_arrow_thread_pool(toy_cache, toy_logs_dir, tmp_path):
    """The cache index, the canonical logs and map tables, and a predictions file are read without
    Arrow's thread pool, whose teardown at exit aborts a process that has torch loaded
    (`riskprep.parquet`); ``pyarrow.parquet.read_table`` in their place starts a pool thread."""
    proc = subprocess.run(
        [sys.executable, "-c", ARROW_THREADS, toy_cache, str(toy_logs_dir), str(tmp_path / "p.pq")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr
    before, after, n_index, n_samples, n_map_rows, n_read = map(int, proc.stdout.split())
    assert n_index == len(RiskCache(toy_cache).index) and n_samples > 0 and n_map_rows > 0
    assert n_read == 3
    assert after == before
