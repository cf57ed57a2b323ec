"""The trajectory codebook, learned from the train split only (paper sec. III-A).

For every train sample with a complete future, the residual of its GT lidar-origin future against
the straight reference at the current speed along the current heading (past poses only) is
grouped by (speed bin, command). Each group's residuals are clustered into
``codebook.prototypes`` prototypes by scikit-learn's k-means (fixed seed, ``n_init=10``).

Small groups: for each command, a group with fewer than ``codebook.min_group`` futures is merged
with its neighbouring speed bin (the neighbour with fewer futures; the lower one on a tie),
repeatedly, until every merged group is large enough or a single group spans all bins. If a
command has fewer than ``codebook.prototypes`` futures in all, its groups pool the futures of all
commands. Every group records which bins and commands it pooled.

Prototypes are ordered by cluster size, largest first (ties by position), so candidate 0 is the
group's most frequent manoeuvre. The codebook is stored as JSON with its own hash (sha256 of its
canonical content), so a cache records exactly which codebook it used.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from riskprep.errors import CodebookError
from riskprep.schema import COMMANDS
from riskprep.sources.base import CanonicalLogs
from riskprep.spec import CacheSpec, canonical_json
from riskprep.states import ego_future, ego_speed_heading, planning_frame
from riskprep.trajectory import command_of, reference_path

CODEBOOK_SCHEMA = 1


def speed_bin(edges: np.ndarray, speed: float) -> int:
    """Index of the speed bin (lower ``edges``, m/s) holding ``speed``, clipped to the first and
    the last."""
    return int(np.clip(np.searchsorted(edges, speed, side="right") - 1, 0, len(edges) - 1))


@dataclass(frozen=True)
class Codebook:
    """Residual prototypes per (speed bin, command) group.

    Attributes:
        speed_bins: ascending speed bin edges (m/s), the last bin open.
        prototypes: (n_bins, 3, P, T, 2) float64 residuals (metres, planning frame) per bin and
            command (0 right, 1 left, 2 straight).
        counts: (n_bins, 3) training futures behind each group's prototypes (after merging).
        pooled: (n_bins, 3) text naming the bins and commands each group pooled.
        keyframe_interval: seconds per step of the reference path.
        n_train: train samples with a complete future used in all.
        hash: sha256 hex of the canonical content.
    """

    speed_bins: tuple[float, ...]
    prototypes: np.ndarray
    counts: np.ndarray
    pooled: tuple[tuple[str, ...], ...]
    keyframe_interval: float
    n_train: int
    hash: str

    def speed_bin(self, speed: float) -> int:
        return speed_bin(self.speed_bins, speed)

    def residuals(self, speed: float, command: int) -> np.ndarray:
        """(P, T, 2) prototypes of the group of ``speed`` (m/s) and ``command``."""
        return self.prototypes[self.speed_bin(speed), command]


@dataclass(frozen=True)
class TrainFutures:
    """Residuals of the train split's complete futures with their group keys."""

    residuals: np.ndarray  # (N, T, 2)
    speed_bin: np.ndarray  # (N,)
    command: np.ndarray  # (N,)


def train_futures(logs: CanonicalLogs, spec: CacheSpec) -> TrainFutures:
    """Residuals against the constant-speed straight reference of every train sample with a
    full future."""
    edges = np.asarray(spec.codebook.speed_bins)
    steps, dt = spec.time.future, spec.time.keyframe_interval
    split = logs.samples.column("split").to_pylist()
    res, bins, cmds = [], [], []
    for row in range(len(logs.sample_tokens)):
        if split[row] != "train":
            continue
        frame = planning_frame(logs, row)
        fut = ego_future(logs, row, frame, steps)
        if not fut.mask.all():
            continue
        speed, heading = ego_speed_heading(logs, row, frame)
        res.append(fut.xy - reference_path(speed, heading, steps, dt))
        bins.append(speed_bin(edges, speed))
        cmds.append(command_of(fut.xy, fut.mask))
    shape = (len(res), steps, 2)
    return TrainFutures(
        np.asarray(res, dtype=np.float64).reshape(shape),
        np.asarray(bins, int),
        np.asarray(cmds, int),
    )


def _merge_bins(counts: list[int], min_group: int) -> list[list[int]]:
    """Consecutive speed bins merged until every group holds >= min_group futures (module doc)."""
    groups = [[b] for b in range(len(counts))]
    size = [counts[b] for b in range(len(counts))]
    while len(groups) > 1 and min(size) < min_group:
        i = int(np.argmin(size))
        if i == 0:
            j = 1
        elif i == len(groups) - 1:
            j = i - 1
        else:
            j = i - 1 if size[i - 1] <= size[i + 1] else i + 1
        lo, hi = min(i, j), max(i, j)
        groups[lo : hi + 1] = [groups[lo] + groups[hi]]
        size[lo : hi + 1] = [size[lo] + size[hi]]
    return groups


def _kmeans(x: np.ndarray, k: int, seed: int) -> np.ndarray:
    """k prototypes of rows of x, ordered by cluster size (largest first)."""
    import warnings

    from sklearn.cluster import KMeans
    from sklearn.exceptions import ConvergenceWarning
    from threadpoolctl import threadpool_limits

    # One thread: the OpenMP reductions of a multi-threaded fit need not add up in the same order
    # twice, and the codebook (hence every candidate) must be byte-identical from build to build.
    with warnings.catch_warnings(), threadpool_limits(1):
        # fewer distinct futures than k: repeats are fine
        warnings.simplefilter("ignore", ConvergenceWarning)
        km = KMeans(n_clusters=k, n_init=10, random_state=seed).fit(x)
    sizes = np.bincount(km.labels_, minlength=k)
    order = np.lexsort((np.arange(k), -sizes))
    return km.cluster_centers_[order]


def fit_codebook(logs: CanonicalLogs, spec: CacheSpec) -> Codebook:
    """Fit the codebook on the train split of ``logs`` (val/test samples never enter).

    Raises:
        CodebookError: if the train split has fewer complete futures than ``codebook.prototypes``.
    """
    cb = spec.codebook
    data = train_futures(logs, spec)
    n_bins, p, steps = len(cb.speed_bins), cb.prototypes, spec.time.future
    if len(data.residuals) < p:
        raise CodebookError(
            f"codebook: the train split of {logs.root} has {len(data.residuals)} samples "
            f"with a complete future; at least codebook.prototypes = {p} are needed"
        )
    flat = data.residuals.reshape(len(data.residuals), -1)
    protos = np.zeros((n_bins, 3, p, steps, 2))
    counts = np.zeros((n_bins, 3), dtype=np.int64)
    pooled = [["" for _ in COMMANDS] for _ in range(n_bins)]
    for command in range(len(COMMANDS)):
        mine = data.command == command
        commands = [command] if mine.sum() >= p else [0, 1, 2]
        use = np.isin(data.command, commands)
        per_bin = [int(np.sum(use & (data.speed_bin == b))) for b in range(n_bins)]
        for bins in _merge_bins(per_bin, cb.min_group):
            sel = use & np.isin(data.speed_bin, bins)
            if sel.sum() < p:  # only possible when every bin of the command together is too small
                sel = use
            centres = _kmeans(flat[sel], p, cb.seed).reshape(p, steps, 2)
            label = f"bins {bins[0]}-{bins[-1]}, commands {'+'.join(COMMANDS[c] for c in commands)}"
            for b in bins:
                protos[b, command] = centres
                counts[b, command] = int(sel.sum())
                pooled[b][command] = label
    return _finish(
        tuple(cb.speed_bins),
        protos,
        counts,
        tuple(tuple(r) for r in pooled),
        spec.time.keyframe_interval,
        len(data.residuals),
    )


def _content(speed_bins, prototypes, counts, pooled, keyframe_interval, n_train) -> dict[str, Any]:
    return {
        "schema": CODEBOOK_SCHEMA,
        "speed_bins": list(speed_bins),
        "keyframe_interval": keyframe_interval,
        "n_train": int(n_train),
        "prototypes": np.asarray(prototypes).tolist(),
        "counts": np.asarray(counts).tolist(),
        "pooled": [list(r) for r in pooled],
    }


def _finish(speed_bins, prototypes, counts, pooled, keyframe_interval, n_train) -> Codebook:
    content = _content(speed_bins, prototypes, counts, pooled, keyframe_interval, n_train)
    digest = hashlib.sha256(canonical_json(content).encode()).hexdigest()
    return Codebook(
        tuple(speed_bins),
        np.asarray(prototypes, dtype=np.float64),
        np.asarray(counts),
        tuple(tuple(r) for r in pooled),
        float(keyframe_interval),
        int(n_train),
        digest,
    )


def dumps_codebook(codebook: Codebook) -> str:
    """The codebook as JSON text (its content plus its hash)."""
    content = _content(
        codebook.speed_bins,
        codebook.prototypes,
        codebook.counts,
        codebook.pooled,
        codebook.keyframe_interval,
        codebook.n_train,
    )
    return json.dumps({**content, "hash": codebook.hash}) + "\n"


def loads_codebook(text: str, where: str = "<codebook>") -> Codebook:
    """Parse codebook JSON text, checking its schema and hash."""
    data = json.loads(text)
    if data.get("schema") != CODEBOOK_SCHEMA:
        raise CodebookError(f"{where}: codebook schema {data.get('schema')} != {CODEBOOK_SCHEMA}")
    stored = data.pop("hash", None)
    cb = _finish(
        data["speed_bins"],
        data["prototypes"],
        data["counts"],
        data["pooled"],
        data["keyframe_interval"],
        data["n_train"],
    )
    if cb.hash != stored:
        raise CodebookError(f"{where}: content does not match its hash (corrupted or edited)")
    return cb


def save_codebook(codebook: Codebook, path: str | Path) -> Path:
    """Write the codebook as JSON (atomically); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(dumps_codebook(codebook))
    tmp.replace(path)
    return path


def load_codebook(path: str | Path) -> Codebook:
    """Read a codebook JSON written by `save_codebook`, checking its schema and hash."""
    return loads_codebook(Path(path).read_text(), str(path))


def render_codebook(codebook: Codebook, spec: CacheSpec, path: str | Path) -> Path:
    """PNG: one panel per (speed bin, command), its candidate paths at the bin's lower speed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_bins = len(codebook.speed_bins)
    fig, axes = plt.subplots(len(COMMANDS), n_bins, figsize=(2.4 * n_bins, 7.5), squeeze=False)
    steps, dt = codebook.prototypes.shape[-2], codebook.keyframe_interval
    for b in range(n_bins):
        speed = (
            codebook.speed_bins[b]
            if b + 1 == n_bins
            else 0.5 * (codebook.speed_bins[b] + codebook.speed_bins[b + 1])
        )
        ref = reference_path(speed, np.pi / 2, steps, dt)
        for c in range(len(COMMANDS)):
            ax = axes[c, b]
            for k, res in enumerate(codebook.prototypes[b, c]):
                line = np.vstack([[0, 0], ref + res])
                ax.plot(line[:, 0], line[:, 1], "-o", ms=2, lw=1.2 if k else 2.2)
            ax.plot(np.r_[0, ref[:, 0]], np.r_[0, ref[:, 1]], "k:", lw=1)
            ax.set_title(f"{COMMANDS[c]}, v~{speed:.1f} m/s\nn={codebook.counts[b, c]}", fontsize=7)
            ax.set_aspect("equal", adjustable="datalim")
            ax.tick_params(labelsize=6)
    fig.suptitle(
        f"codebook {codebook.hash[:12]} ({codebook.n_train} train futures); dotted: reference",
        fontsize=9,
    )
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
