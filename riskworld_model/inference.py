"""Inference passes of a checkpoint over a cache split: the `Inference` record the evaluation and
its diagnostics read, and the inputs' switches of the ablations (history order, cross-scene
features).

`run_inference` runs the network over a dataset in order under ``torch.inference_mode`` and keeps,
per sample, what the rows, the PRI diagnostics and the forecast table need: the selections, every
candidate step's p^C, p^F, correction b, gain gamma, contrast factor tanh(|dE| / sqrt d) and
rho^F / rho^C, the GT collision labels, the collision kind of the anchor's steps (incoming or
persistent, `riskprep.raster.collide.collision_kinds` on the cache's object boxes) and the
forecast O_t at the 1 / 2 / 3 s steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from riskprep.errors import InputError
from riskprep.raster.collide import collision_kinds
from riskworld_model.config import RiskWorldConfig
from riskworld_model.data import RiskCacheDataset, collate
from riskworld_model.intervention import at_candidate
from riskworld_model.losses import collision_label_mask, to_world
from riskworld_model.model import EXPERT_INPUTS, RiskWorld

HISTORY_AXES = {"risk_hist": 1, "ego_hist": 1, "actors": 2, "actors_mask": 2}
"""Inputs with a history axis (oldest frame first) and its position."""

NONE, INCOMING, PERSISTENT = 0, 1, 2
"""Collision kinds of a step (`riskprep.raster.collide.collision_kinds`): no object met, an
occupant that arrives after t = 0 (PRI's scope), or one already there at t = 0 (CSR's scope)."""


@dataclass(frozen=True)
class Inference:
    """Per-sample results of one pass over a split, in dataset order (ascending cache rows).

    Attributes:
        rows: (N,) cache rows.
        selected, anchor, bcs_choice, oracle: (N,) int64 candidate indices: the selection, the CSR
            anchor k_C, the BCS choice, and the lowest GT 3 s error (``cand_err``).
        candidates: (N, K, T, 3) float32 x, y (m), heading (rad).
        pred_last: (N, H_w, W_w) float32 predicted occupancy O_T on the world grid.
        gt_first, gt_last: (N, H_w, W_w) bool GT occupancy at t = 0 and T pooled to the world grid
            (any occupied risk cell).
        forecast: (N, n, H_w, W_w) float16 O_t at the prefix steps (1 / 2 / 3 s).
        occ0: (N, H_w, W_w) float16 the current occupancy O_0 (the persistence reference).
        triggered: (N,) bool, the trigger rule fired for the anchor.
        eligible: (N, K) bool, k satisfies eq:replacement_constraints.
        constraints: (N, K, 4) bool, each row of eq:replacement_constraints
            (`riskworld_model.intervention.CONSTRAINTS`).
        p_csr, p_future: (N, K, T) float32 p^C and p^F.
        correction, gain, contrast: (N, K, T) float32 b, gamma and tanh(|dE| / sqrt d).
        rho_future, rho_persistence: (N, K, T) float32 rho^F, rho^C.
        risk_csr, risk_future: (N, K, J) float32 r^C and r^F.
        labelled: (N, K, T) bool, the collision label is valid (the keyframe exists).
        collides: (N, K, T) bool GT collision label (False where not labelled).
        anchor_kind: (N, T) uint8 collision kind of the anchor's steps (`NONE`, `INCOMING`,
            `PERSISTENT`, from the cache's ``fut_boxes``).
    """

    rows: np.ndarray
    selected: np.ndarray
    anchor: np.ndarray
    bcs_choice: np.ndarray
    oracle: np.ndarray
    candidates: np.ndarray
    pred_last: np.ndarray
    gt_first: np.ndarray
    gt_last: np.ndarray
    forecast: np.ndarray
    occ0: np.ndarray
    triggered: np.ndarray
    eligible: np.ndarray
    constraints: np.ndarray
    p_csr: np.ndarray
    p_future: np.ndarray
    correction: np.ndarray
    gain: np.ndarray
    contrast: np.ndarray
    rho_future: np.ndarray
    rho_persistence: np.ndarray
    risk_csr: np.ndarray
    risk_future: np.ndarray
    labelled: np.ndarray
    collides: np.ndarray
    anchor_kind: np.ndarray

    def paths(self, choice: np.ndarray) -> np.ndarray:
        """(N, T, 2) float64 x, y of the candidate ``choice`` (N,) of every sample."""
        return self.candidates[np.arange(len(choice)), choice, :, :2].astype(np.float64)

    def at(self, name: str, choice: np.ndarray) -> np.ndarray:
        """Field ``name`` (N, K, ...) at candidate ``choice`` (N,) of every sample: (N, ...)."""
        return getattr(self, name)[np.arange(len(choice)), choice]


def permute_history(inputs: dict[str, Tensor], order: Tensor) -> dict[str, Tensor]:
    """Inputs with the earlier history frames of sample b reordered by ``order[b]``, the current
    frame kept.

    Args:
        inputs: network inputs (B first); the `HISTORY_AXES` inputs are permuted.
        order: (B, T_h - 1) long, a permutation of 0..T_h-2 per sample (new frame i = old
            ``order[b, i]``).
    """
    b = torch.arange(order.shape[0], device=order.device)[:, None]
    n = order.shape[1]
    out = dict(inputs)
    for key, axis in HISTORY_AXES.items():
        x = inputs[key].movedim(axis, 1)
        out[key] = torch.cat([x[b, order], x[:, n:]], dim=1).movedim(1, axis)
    return out


def derangements(n: int, frames: int, seed: int) -> np.ndarray:
    """(n, frames) int64: one seeded permutation of 0..frames-1 per sample with no frame in
    place."""
    if frames < 2:
        raise InputError(f"shuffling the history needs >= 2 earlier frames, got {frames}")
    rng = np.random.default_rng(seed)
    out = np.empty((n, frames), dtype=np.int64)
    for i in range(n):
        p = rng.permutation(frames)
        while (p == np.arange(frames)).any():
            p = rng.permutation(frames)
        out[i] = p
    return out


def _loader(dataset: RiskCacheDataset, batch: int) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(dataset, batch_size=batch, shuffle=False, collate_fn=collate)


class ShuffleError(InputError):
    """A split cannot be shuffled across scenes (one scene holds more than half of its samples)."""


def cross_scene_donors(scenes: np.ndarray, seed: int) -> np.ndarray:
    """A seeded permutation of the N samples that never maps a sample to one of its own scene.

    The scenes are laid end to end in a random order, each one's samples in a random order; every
    sample takes as donor the sample m places further along that ring (m = the size of the largest
    scene), which lies in another scene as long as no scene holds more than half of the samples.

    Args:
        scenes: (N,) scene of each sample.
        seed: the seed.

    Returns:
        (N,) int64 donor positions.
    """
    n = len(scenes)
    _, inverse, counts = np.unique(scenes, return_inverse=True, return_counts=True)
    m = int(counts.max()) if n else 0
    if 2 * m > n:
        raise ShuffleError(
            f"a cross-scene shuffle needs every scene to hold at most half of the {n} samples; "
            f"one holds {m}"
        )
    rng = np.random.default_rng(seed)
    # ring position -> sample
    ring = np.lexsort((rng.random(n), rng.permutation(len(counts))[inverse]))
    donors = np.empty(n, dtype=np.int64)
    donors[ring] = ring[(np.arange(n) + m) % n]
    return donors


def step_kinds(batch, paths: Tensor, config: RiskWorldConfig) -> np.ndarray:
    """(B, T) uint8 collision kinds of one path per sample (B, T, 3), from ``fut_boxes``."""
    boxes = batch["fut_boxes"][..., :5].double().cpu().numpy()
    mask = batch["fut_boxes_mask"].cpu().numpy()
    poses = paths.double().cpu().numpy()
    return np.stack(
        [
            collision_kinds(
                np.ascontiguousarray(poses[i : i + 1, :, :2]),
                np.ascontiguousarray(poses[i : i + 1, :, 2]),
                config.ego_length,
                config.ego_width,
                config.ego_lidar_offset,
                np.ascontiguousarray(boxes[i]),
                np.ascontiguousarray(mask[i]),
            )[0]
            for i in range(len(poses))
        ]
    )


def run_inference(
    model: RiskWorld,
    dataset: RiskCacheDataset,
    batch: int,
    device: str,
    variant: str = "full",
    risk_features: str = "normal",
    history_order: np.ndarray | None = None,
    donors: np.ndarray | None = None,
) -> Inference:
    """Run the network over ``dataset`` in order, under ``torch.inference_mode``.

    Args:
        model: the network in eval mode on ``device``.
        dataset: a `RiskCacheDataset` reading at least `riskworld_model.stages.EVAL_FIELDS` and
            `riskworld_model.stages.DIAGNOSTIC_FIELDS`.
        batch: samples per forward.
        device: torch device string.
        variant, risk_features: the inference switches of `RiskWorld.forward`.
        history_order: (N, T_h - 1) per-sample permutations of the earlier history frames
            (`permute_history`), or None for chronological history.
        donors: (N,) dataset positions whose RiskExpert features each sample receives, needed by
            (and only by) ``risk_features="shuffle"`` (`cross_scene_donors`).
    """
    cfg = model.config
    parts: dict[str, list[np.ndarray]] = {f: [] for f in Inference.__dataclass_fields__}
    start = 0
    with torch.inference_mode():
        for raw in _loader(dataset, batch):
            b = raw.to(device)
            inputs = b.data
            if history_order is not None:
                order = torch.from_numpy(history_order[start : start + len(b)]).to(device)
                inputs = permute_history(inputs, order)
            donor = None
            if donors is not None:
                given = dataset.__getitems__(donors[start : start + len(b)].tolist()).to(device)
                donor = {key: given[key] for key in EXPERT_INPUTS}
            out = model(inputs, variant, risk_features, donor)
            gt = to_world(b["occ"][:, [0, -1]], cfg, "max") > 0
            labelled = collision_label_mask(b)
            values = {
                "rows": b["row"],
                "selected": out["selected"],
                "anchor": out["anchor"],
                "bcs_choice": out["bcs_choice"],
                "oracle": b["cand_err"][..., -1].argmin(-1),
                "candidates": b["candidates"],
                "pred_last": out["occ"][:, -1].float(),
                "gt_first": gt[:, 0],
                "gt_last": gt[:, 1],
                "forecast": out["occ"][:, list(cfg.prefix_steps)].half(),
                "occ0": out["occ"][:, 0].half(),
                "triggered": out["triggered"],
                "eligible": out["eligible"],
                "constraints": out["constraints"],
                "p_csr": out["p_csr"],
                "p_future": out["p_future"],
                "correction": out["correction"],
                "gain": out["gain"],
                "contrast": out["contrast"],
                "rho_future": out["rho_future"],
                "rho_persistence": out["rho_persistence"],
                "risk_csr": out["risk_csr"],
                "risk_future": out["risk_future"],
                "labelled": labelled,
                "collides": b["cand_coll"].bool() & labelled,
            }
            for k, v in values.items():
                parts[k].append(v.cpu().numpy())
            parts["anchor_kind"].append(
                step_kinds(b, at_candidate(b["candidates"], out["anchor"]), cfg)
            )
            start += len(b)
    return Inference(**{k: np.concatenate(v) for k, v in parts.items()})
