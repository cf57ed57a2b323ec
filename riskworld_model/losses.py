"""Training objectives of the four stages (paper sec. III-E), from a forward output and a batch.

Every loss returns ``(total, components)`` with scalar tensors; components are detached floats
for the metrics log. Targets on the risk grid (``occ``, ``flow``, ``source``, ``sink``) meet the
world-grid outputs through `to_world`; world cells outside the risk grid (a visual grid larger
than the risk extent) have no target and are masked out by the model's ``coverage``. Masks: a
future step counts only where its keyframe exists (``ego_fut_mask``); prefix- and decision-level
terms use samples with a complete future only.

* ``expert``: RiskExpert's future risk-field reconstruction, BCE on the soft targets ``risk_fut``.
* ``scorer``: fusion and current-world scoring: BCE of the BCS and CSR collision logits on
  ``cand_coll``, smooth-L1 of both prefix-error heads on ``cand_err``, and BCE of the current
  occupancy O_0 (from its logits) on ``occ[0]``, the current-state evidence CSR reads.
* ``evolution``: the paper's three terms: occupancy BCE of O_t for t >= 1, masked smooth-L1 on the
  backward flow, balanced BCE on source / sink events. ``evolution_pri_loss`` adds a BCE of p^F on
  the collision labels (not in the paper; the ``--pri-bce`` option of `riskworld_model.stages`).
* ``calibration`` (``eq:calibration_objective``): L_BCE + L_Brier + lambda_f L_focal + L_hard +
  lambda_a L_aux + lambda_r <b^2>, on p^F; see `calibration_loss`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from riskworld_model.config import RiskWorldConfig
from riskworld_model.grid import resample
from riskworld_model.intervention import at_candidate, planning_risk_summary


@dataclass(frozen=True)
class CalibrationWeights:
    """Weights and constants of ``eq:calibration_objective`` (the paper publishes none).

    Attributes:
        focal: lambda_f, weight of the focal term. Default 1.0.
        aux: lambda_a, weight of the auxiliary objective. Default 0.5.
        correction: lambda_r, weight of the mean squared correction <b^2>. Default 0.01.
        gamma: focal exponent. Default 2.0.
        hard: focal terms per sample averaged by the hard-example term (the largest). Default 8.
        margin: ranking margin on risk summaries. Default 0.05.
        false_safe: a colliding candidate whose largest risk component is below this is penalized
            by the shortfall. Default 0.2.
        error_window: metres; a pair (k, BCS choice) is compared only if k's GT 3 s error is
            within this of the BCS choice's (annotated errors select training pairs only).
            Default 0.5.
    """

    focal: float = 1.0
    aux: float = 0.5
    correction: float = 0.01
    gamma: float = 2.0
    hard: int = 8
    margin: float = 0.05
    false_safe: float = 0.2
    error_window: float = 0.5


def _logged(parts: dict[str, Tensor]) -> dict[str, float]:
    """The components as floats, with one device-to-host copy for all of them."""
    values = torch.stack([v.detach().float() for v in parts.values()]).tolist()
    return dict(zip(parts, values, strict=True))


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of x over mask (broadcast), 0 if the mask is empty."""
    mask = mask.to(x.dtype).expand_as(x)
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def to_world(x: Tensor, config: RiskWorldConfig, reduce: str) -> Tensor:
    """Risk-grid maps (..., H, W) on the world grid: block ``max`` or ``mean`` at the feature stride
    without visual features, bilinear resampling onto the visual grid otherwise."""
    lead = x.shape[:-2]
    flat = x.reshape(-1, 1, *x.shape[-2:]).float()
    if config.visual == "none":
        s = config.feature_stride
        out = F.max_pool2d(flat, s) if reduce == "max" else F.avg_pool2d(flat, s)
    else:
        out, _ = resample(flat, config.risk_grid, config.world_grid)
        out = (out > 0).float() if reduce == "max" else out
    return out.reshape(*lead, *out.shape[-2:])


def _bce_prob(p: Tensor, y: Tensor) -> Tensor:
    """Elementwise BCE of probabilities (clamped away from 0 and 1)."""
    p = p.clamp(1e-6, 1 - 1e-6)
    return -(y * torch.log(p) + (1 - y) * torch.log1p(-p))


def _balanced_bce(logits: Tensor, y: Tensor, mask: Tensor) -> Tensor:
    """Mean of the positive-cell and negative-cell BCE means (rare events weigh as much as the
    rest)."""
    loss = F.binary_cross_entropy_with_logits(logits, y, reduction="none")
    mask = mask.to(loss.dtype).expand_as(loss)
    pos, neg = mask * y, mask * (1 - y)
    terms = [(loss * w).sum() / w.sum() for w in (pos, neg) if w.sum() > 0]
    return torch.stack(terms).mean() if terms else loss.sum() * 0.0


def collision_label_mask(batch) -> Tensor:
    """(B, K, T) validity of collision labels: a labelled candidate step of an existing keyframe."""
    return batch["cand_coll_mask"].bool() & batch["ego_fut_mask"].bool()[:, None, :]


def _horizon_mask(batch, config: RiskWorldConfig) -> Tensor:
    """(B, n) whether each prefix horizon has a valid step (prefix errors are defined)."""
    m = batch["ego_fut_mask"].bool()
    return torch.stack([m[:, :n].any(dim=1) for n in config.prefix_steps], dim=1)


def expert_loss(
    out: dict[str, Tensor], batch, config: RiskWorldConfig
) -> tuple[Tensor, dict[str, float]]:
    """RiskExpert pretraining: BCE of ``risk_fut_logits`` on ``risk_fut`` at existing future
    steps."""
    loss = F.binary_cross_entropy_with_logits(
        out["risk_fut_logits"], batch["risk_fut"], reduction="none"
    )
    total = masked_mean(loss, batch["ego_fut_mask"][:, :, None, None, None])
    return total, _logged({"risk_fut_bce": total})


def scorer_loss(
    out: dict[str, Tensor], batch, config: RiskWorldConfig
) -> tuple[Tensor, dict[str, float]]:
    """Current-world scoring: collision BCE (BCS, CSR), prefix-error smooth-L1, and the O_0 BCE."""
    y = batch["cand_coll"].float()
    m = collision_label_mask(batch)
    hm = _horizon_mask(batch, config)[:, None, :]
    occ0 = to_world(batch["occ"][:, 0].float(), config, "mean")  # soft occupancy on the world grid
    covered = out["coverage"][:, 0].expand_as(occ0)  # world cells with a target (risk grid)
    parts = {
        "bcs_bce": masked_mean(
            F.binary_cross_entropy_with_logits(out["bcs_logits"], y, reduction="none"), m
        ),
        "csr_bce": masked_mean(
            F.binary_cross_entropy_with_logits(out["csr_logits"], y, reduction="none"), m
        ),
        "bcs_err": masked_mean(
            F.smooth_l1_loss(out["bcs_errors"], batch["cand_err"], reduction="none"), hm
        ),
        "csr_err": masked_mean(
            F.smooth_l1_loss(out["pred_errors"], batch["cand_err"], reduction="none"), hm
        ),
        "occ0_bce": masked_mean(
            F.binary_cross_entropy_with_logits(out["occ0_logits"], occ0, reduction="none"),
            covered,
        ),
    }
    return sum(parts.values()), _logged(parts)


def _evolution_parts(out: dict[str, Tensor], batch, config: RiskWorldConfig) -> dict[str, Tensor]:
    valid = batch["ego_fut_mask"].bool()  # (B, T): future step t exists
    covered = out["coverage"][0, 0].bool()  # world cells inside the risk grid, where targets are
    occ = to_world(batch["occ"][:, 1:].float(), config, "mean")  # soft occupancy on the world grid
    occ_t = masked_mean(_bce_prob(out["occ"][:, 1:], occ), valid[:, :, None, None] & covered)
    fmask = batch["flow_mask"].float()
    fsum = to_world(batch["flow"] * fmask[:, :, None], config, "mean")
    fcnt = to_world(fmask, config, "mean")[:, :, None]
    flow_target = fsum / fcnt.clamp_min(1e-6)
    flow_valid = (fcnt > 0) & valid[:, :, None, None, None] & covered
    flow = masked_mean(F.smooth_l1_loss(out["flow"], flow_target, reduction="none"), flow_valid)
    steps = valid[:, :, None, None] & covered
    source = _balanced_bce(
        out["source_logits"], to_world(batch["source"].float(), config, "max"), steps
    )
    sink = _balanced_bce(out["sink_logits"], to_world(batch["sink"].float(), config, "max"), steps)
    return {"occ_bce": occ_t, "flow_l1": flow, "source_bce": source, "sink_bce": sink}


def evolution_loss(
    out: dict[str, Tensor], batch, config: RiskWorldConfig
) -> tuple[Tensor, dict[str, float]]:
    """Occupancy evolution (the paper's terms): O_t BCE, masked flow smooth-L1, balanced
    source/sink BCE."""
    parts = _evolution_parts(out, batch, config)
    return sum(parts.values()), _logged(parts)


def evolution_pri_loss(
    out: dict[str, Tensor], batch, config: RiskWorldConfig
) -> tuple[Tensor, dict[str, float]]:
    """`evolution_loss` plus BCE of p^F on the collision labels, whose gradient trains PRI's
    evidence encoder and bridge and reaches the evolution module through the contrasts (not in the
    paper)."""
    pri = masked_mean(
        _bce_prob(out["p_future"], batch["cand_coll"].float()), collision_label_mask(batch)
    )
    parts = {**_evolution_parts(out, batch, config), "pri_bce": pri}
    return sum(parts.values()), _logged(parts)


def _hinge_pairs(r: Tensor, worse: Tensor, better: Tensor, margin: float) -> Tensor:
    """Mean over pairs (i worse, j better) within a sample of max(0, margin - (r_i - r_j)): (B, K)
    inputs."""
    diff = r[:, :, None] - r[:, None, :]  # r_i - r_j
    pairs = worse[:, :, None] & better[:, None, :]
    return masked_mean(F.relu(margin - diff), pairs)


def calibration_loss(
    out: dict[str, Tensor],
    batch,
    config: RiskWorldConfig,
    w: CalibrationWeights = CalibrationWeights(),
) -> tuple[Tensor, dict[str, float]]:
    """``eq:calibration_objective`` on p^F (only the bridge has gradients in this stage).

    * L_BCE: per-step BCE of p^F on the collision labels (valid candidate steps).
    * L_Brier: squared error of the risk summaries r^F (prefix means and tail) against the same
      summaries of the labels (samples with a complete future).
    * L_focal: focal BCE (exponent ``gamma``) per valid step; L_hard: mean of each sample's ``hard``
      largest focal terms.
    * L_aux: feasibility ranking (a candidate colliding within 3 s should carry more 3 s risk than
      a collision-free one, by ``margin``), false-safe penalty (a colliding candidate whose largest
      risk component is below ``false_safe``), prefix and late-horizon hazard of the BCS-selected
      candidate (BCE of its risk components on its any-collision labels), and pairwise comparisons
      against it (within ``error_window`` of its GT error, the safer candidate should carry less
      risk).
    * <b^2>: the mean squared correction over valid candidate steps.
    """
    p, y = out["p_future"], batch["cand_coll"].float()
    m = collision_label_mask(batch)
    full = batch["ego_fut_mask"].bool().all(dim=1)  # (B,)
    r = out["risk_future"]  # (B, K, J)
    bce = masked_mean(_bce_prob(p, y), m)
    brier = masked_mean(
        (r - planning_risk_summary(y, config.prefix_steps)) ** 2, full[:, None, None]
    )
    pt = torch.where(y > 0, p, 1 - p).clamp(1e-6, 1.0)
    focal_terms = -((1 - pt) ** w.gamma) * torch.log(pt) * m
    focal = masked_mean(focal_terms, m)
    hard = focal_terms.flatten(1).topk(min(w.hard, focal_terms[0].numel()), dim=1).values.mean()
    any3 = (y * m).amax(dim=-1) > 0  # (B, K): collides within the horizon
    ranked = full[:, None]
    r3 = r[..., len(config.prefix_steps) - 1]  # (B, K) the 3 s prefix component
    rank = _hinge_pairs(r3, any3 & ranked, ~any3 & ranked, w.margin)
    false_safe = masked_mean(F.relu(w.false_safe - r.amax(dim=-1)), any3 & ranked)
    kb = out["bcs_choice"].long()
    rb = at_candidate(r, kb)  # (B, J)
    yb = at_candidate(planning_risk_summary(y, config.prefix_steps, "max"), kb)
    hazard = masked_mean(_bce_prob(rb, yb), full[:, None])
    err = batch["cand_err"][..., -1]  # (B, K) GT 3 s error
    err_b = at_candidate(err, kb)[:, None]
    near = (err <= err_b + w.error_window) & ranked
    any_b = at_candidate(any3, kb)[:, None]
    r3b = at_candidate(r3, kb)[:, None]
    safer = near & ~any3 & any_b  # k safer than the BCS choice: want r_k + margin <= r_b
    riskier = near & any3 & ~any_b  # k riskier: want r_k >= r_b + margin
    pairwise = masked_mean(F.relu(w.margin - (r3b - r3)), safer) + masked_mean(
        F.relu(w.margin - (r3 - r3b)), riskier
    )
    aux = rank + false_safe + hazard + pairwise
    correction = masked_mean(out["correction"] ** 2, m)
    parts = {
        "bce": bce,
        "brier": brier,
        "focal": w.focal * focal,
        "hard": hard,
        "aux": w.aux * aux,
        "correction": w.correction * correction,
    }
    logged = _logged(
        {**parts, "rank": rank, "false_safe": false_safe, "hazard": hazard, "pairwise": pairwise}
    )
    return sum(parts.values()), logged
