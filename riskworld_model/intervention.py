"""Persistence-referenced intervention (PRI, paper sec. III-D: eq:incoming_risk_calibration,
eq:planning_risk_summary, eq:replacement_constraints, eq:selection_objective).

**Future-risk correction.** Each candidate k at step t queries the forecast (O_t, S_t) and a
persistence reference that repeats (O_0, S_0), at the same locations: a square patch of points
centred on the footprint centre and aligned with the current ego frame (`grid.query_patch`), with
the footprint mask of the candidate's oriented ego rectangle (points inside it and inside the world
grid are the *valid footprint cells*). One evidence encoder, conditioned identically on the
candidate pose and step, turns each query into E^F_{k,t}, E^C_{k,t} (width d); rho^F, rho^C are the
maximum occupancy over the valid footprint cells. The incoming-risk bridge, a GRU over the steps of
the contrasts (dE, d rho), gives z_{k,t}, and

    gamma = [softplus(z) - log 2]_+,   b = beta gamma tanh(|dE| / sqrt d) [d rho]_+,
    p^F = sigmoid(c^C + b)  >=  p^C = sigmoid(c^C).

Only incoming-risk correction is modelled (outgoing-risk release and future-error correction are
disabled, as in the paper).

**Constrained replacement.** Risk components j per candidate: the mean probability over the
1/2/3 s prefixes and the tail 1 - (1 - p_{T-1})(1 - p_T). The anchor k_C is CSR's choice (see
`anchor_index`). Intervention triggers when the anchor's correction is positive at some step and,
for some j, r^F_{k_C,j} > r^C_{k_C,j} + eta or r^C_{k_C,j} <= tau_j < r^F_{k_C,j}; an alternative
k != k_C is eligible under eq:replacement_constraints; the eligible candidate minimizing J_k
(eq:selection_objective on r^F) replaces the anchor, which is kept otherwise.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from riskworld_model.config import RiskWorldConfig
from riskworld_model.grid import query_patch, sample_points
from riskworld_model.layers import pose_features


def incoming_risk_correction(
    csr_logits: Tensor, z: Tensor, delta_evidence: Tensor, delta_rho: Tensor, beta: float
) -> tuple[Tensor, Tensor, Tensor]:
    """eq:incoming_risk_calibration: the nonnegative collision-logit correction b and p^F.

    Args:
        csr_logits: c^C, (B, K, T).
        z: bridge outputs, (B, K, T).
        delta_evidence: dE = E^F - E^C, (B, K, T, d).
        delta_rho: d rho = rho^F - rho^C, (B, K, T).
        beta: beta >= 0.

    Returns:
        gamma = [softplus(z) - log 2]_+, b = beta gamma tanh(|dE|_2 / sqrt d) [d rho]_+ and
        p^F = sigmoid(c^C + b), each (B, K, T); b >= 0, so p^F >= sigmoid(c^C).
    """
    gamma = F.relu(F.softplus(z) - math.log(2.0))
    contrast = torch.tanh(delta_evidence.norm(dim=-1) / math.sqrt(delta_evidence.shape[-1]))
    b = beta * gamma * contrast * F.relu(delta_rho)
    return gamma, b, torch.sigmoid(csr_logits + b)


def planning_risk_summary(p: Tensor, prefix_steps: tuple[int, ...], reduce: str = "mean") -> Tensor:
    """eq:planning_risk_summary: (B, K, T) per-step probabilities -> (B, K, J) risk components.

    Components: r_h = mean of p over the first n_h steps for each prefix, then the tail
    r_tail = 1 - (1 - p_{T-1})(1 - p_T). ``reduce="max"`` takes the prefix maximum instead (the
    "collides within the prefix" labels of step labels).
    """
    if reduce not in ("mean", "max"):
        raise ValueError(f"reduce must be 'mean' or 'max', got {reduce!r}")
    prefixes = [
        (p[..., :n].mean(-1) if reduce == "mean" else p[..., :n].amax(-1)) for n in prefix_steps
    ]
    tail = 1.0 - (1.0 - p[..., -2]) * (1.0 - p[..., -1])
    return torch.stack([*prefixes, tail], dim=-1)


def weighted_mean(x: Tensor, weights: tuple[float, ...]) -> Tensor:
    """Normalized weighted mean over the last axis: sum_h w_h x_h / sum_h w_h."""
    w = x.new_tensor(weights)
    return (x * w).sum(-1) / w.sum()


def selection_objective(risk: Tensor, errors: Tensor, config: RiskWorldConfig) -> Tensor:
    """eq:selection_objective: J_k = w_max max_j r_{k,j} + w_avg r-bar_k + l-bar_k.

    Args:
        risk: (B, K, J) risk components (prefixes, then tail).
        errors: (B, K, n_prefix) predicted prefix errors in metres.

    Returns:
        (B, K); r-bar is the weighted mean of the prefix components, l-bar that of the errors.
    """
    n = len(config.prefix_horizons)
    return (
        config.objective_max_weight * risk.amax(-1)
        + config.objective_mean_weight * weighted_mean(risk[..., :n], config.risk_prefix_weights)
        + weighted_mean(errors, config.error_prefix_weights)
    )


def anchor_index(csr_risk: Tensor, errors: Tensor, config: RiskWorldConfig) -> Tensor:
    """The CSR anchor k_C: argmin_k of eq:selection_objective evaluated on r^C (ties -> lowest k).

    Args:
        csr_risk: r^C, (B, K, J).
        errors: l, (B, K, n_prefix).

    Returns:
        (B,) long.
    """
    return selection_objective(csr_risk, errors, config).argmin(-1)


def at_candidate(x: Tensor, index: Tensor) -> Tensor:
    """x[b, index[b]] for x (B, K, ...) and index (B,) -> (B, ...)."""
    return x[torch.arange(x.shape[0], device=x.device), index]


def intervention_trigger(
    future_risk: Tensor, csr_risk: Tensor, b: Tensor, anchor: Tensor, config: RiskWorldConfig
) -> Tensor:
    """The trigger rule: a positive anchor correction and, for some component j,
    r^F_{k_C,j} > r^C_{k_C,j} + eta or r^C_{k_C,j} <= tau_j < r^F_{k_C,j}.

    Args:
        future_risk: r^F, (B, K, J).
        csr_risk: r^C, (B, K, J).
        b: corrections, (B, K, T).
        anchor: k_C, (B,).

    Returns:
        (B,) bool.
    """
    r_f, r_c = at_candidate(future_risk, anchor), at_candidate(csr_risk, anchor)
    tau = r_f.new_tensor(config.risk_thresholds)
    exceeds = (r_f > r_c + config.risk_margin) | ((r_c <= tau) & (tau < r_f))
    return (at_candidate(b, anchor) > 0).any(-1) & exceeds.any(-1)


def replacement_constraints(
    future_risk: Tensor, errors: Tensor, anchor: Tensor, config: RiskWorldConfig
) -> Tensor:
    """eq:replacement_constraints: which k != k_C are valid alternatives (component-wise).

    r^F_k <= r^F_{k_C}; some j with r^F_{k,j} + eta < r^F_{k_C,j};
    l-bar_k <= l-bar_{k_C} + delta_mean; l_k <= l_{k_C} + delta_prefix.

    Args:
        future_risk: r^F, (B, K, J).
        errors: l, (B, K, n_prefix) predicted prefix errors.
        anchor: k_C, (B,).

    Returns:
        (B, K) bool, False at the anchor.
    """
    r_a, l_a = at_candidate(future_risk, anchor)[:, None], at_candidate(errors, anchor)[:, None]
    mean, mean_a = (
        weighted_mean(errors, config.error_prefix_weights),
        weighted_mean(l_a, config.error_prefix_weights),
    )
    not_anchor = torch.arange(errors.shape[1], device=errors.device)[None] != anchor[:, None]
    return (
        not_anchor
        & (future_risk <= r_a).all(-1)
        & (future_risk + config.risk_margin < r_a).any(-1)
        & (mean <= mean_a + config.error_mean_slack)
        & (errors <= l_a + config.error_prefix_slack).all(-1)
    )


def constrained_replacement(
    future_risk: Tensor,
    csr_risk: Tensor,
    errors: Tensor,
    b: Tensor,
    anchor: Tensor,
    config: RiskWorldConfig,
) -> dict[str, Tensor]:
    """Select: the eligible candidate of least J_k (on r^F) if intervention triggers, else the
    anchor.

    Returns:
        ``selected`` (B,) long, ``triggered`` (B,) bool, ``eligible`` (B, K) bool and
        ``objective`` (B, K) J_k on r^F.
    """
    objective = selection_objective(future_risk, errors, config)
    eligible = replacement_constraints(future_risk, errors, anchor, config)
    triggered = intervention_trigger(future_risk, csr_risk, b, anchor, config)
    best = objective.masked_fill(~eligible, math.inf).argmin(-1)
    selected = torch.where(triggered & eligible.any(-1), best, anchor)
    return {
        "selected": selected,
        "triggered": triggered,
        "eligible": eligible,
        "objective": objective,
    }


class EvidenceEncoder(nn.Module):
    """Shared evidence encoder: a query patch of [O, S, footprint mask] plus the candidate's pose
    and step -> E (d). The same conditioning is used for the forecast and the persistence query.

    Each patch point is embedded on its own, then the patch is flattened in raster order (so the
    layout relative to the footprint is kept) and projected: two matrix products per query, which
    keeps the per-candidate cost small next to the shared rollout.
    """

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        e, n = config.evidence_width, config.query_patch
        self.point = nn.Linear(config.scene_width + 2, e)
        self.patch = nn.Linear(n * n * e, e)
        self.pose = nn.Linear(4, e)
        self.step = nn.Parameter(0.02 * torch.randn(config.future, e))
        self.out = nn.Sequential(nn.GELU(), nn.Linear(e, e))

    def condition(self, candidates: Tensor) -> Tensor:
        """Candidate conditioning (B, K, T, e) from poses (B, K, T, 3)."""
        return self.pose(pose_features(candidates)) + self.step

    def forward(self, values: Tensor, mask: Tensor, condition: Tensor) -> Tensor:
        """Encode queries.

        Args:
            values: (..., n * n, 1 + S) sampled [O, S] at the patch points (raster order).
            mask: (..., n * n) valid footprint cells.
            condition: (..., e) from `condition`.

        Returns:
            (..., e).
        """
        points = F.gelu(self.point(torch.cat([values, mask[..., None].to(values.dtype)], dim=-1)))
        return self.out(self.patch(points.flatten(-2)) + condition)


BRIDGE_INIT_Z = 1.0
"""Initial bias of the bridge's output z. The gain gamma = [softplus(z) - log 2]_+ and its gradient
are zero wherever z <= 0, so a bridge whose z starts negative for every input never trains: with the
default init, one of the first three ``make repro`` seeds calibrated a bridge that stayed at b = 0.
Starting at z = 1 (gamma = 0.63) the gain is alive at the start of calibration and L_cal decides
where it goes to zero. The paper gives no initialization."""


class IncomingRiskBridge(nn.Module):
    """The incoming-risk bridge: a GRU over the steps of the contrasts [dE, d rho] -> z_{k,t}
    (the output bias starts at `BRIDGE_INIT_Z`)."""

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        self.temporal = nn.GRU(config.evidence_width + 1, config.bridge_width, batch_first=True)
        self.head = nn.Linear(config.bridge_width, 1)
        # draws no random number: other weights unchanged
        nn.init.constant_(self.head.bias, BRIDGE_INIT_Z)

    def forward(self, delta_evidence: Tensor, delta_rho: Tensor) -> Tensor:
        """Contrasts (B, K, T, d) and (B, K, T) -> z (B, K, T)."""
        b, k, t, _ = delta_evidence.shape
        x = torch.cat([delta_evidence, delta_rho[..., None]], dim=-1).reshape(b * k, t, -1)
        return self.head(self.temporal(x)[0]).reshape(b, k, t)


class PersistenceReferencedIntervention(nn.Module):
    """PRI's learned part: evidence queries, contrasts, the bridge and the correction b -> p^F."""

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        self.config = config
        self.evidence = EvidenceEncoder(config)
        self.bridge = IncomingRiskBridge(config)

    def queries(
        self, occ: Tensor, scene: Tensor, candidates: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Forecast and persistence queries at matched locations.

        Args:
            occ: O_0..O_T, (B, T+1, H_w, W_w).
            scene: S_0..S_T, (B, T+1, S, H_w, W_w).
            candidates: (B, K, T, 3) poses.

        Returns:
            forecast and persistence samples of [O, S], each (B, K, T, n * n, 1 + S) (the
            forecast of step t reads (O_t, S_t), the persistence reads (O_0, S_0)), and the
            valid-footprint-cell mask (B, K, T, n * n).
        """
        cfg = self.config
        grid = cfg.world_grid
        b, k, t = candidates.shape[:3]
        points = query_patch(cfg.footprint.centres(candidates), cfg.query_patch, cfg.query_spacing)
        mask = cfg.footprint.contains(points, candidates.float()) & grid.contains(points)
        fields = torch.cat([occ[:, :, None].to(scene.dtype), scene], dim=2)  # (B, T+1, 1+S, H, W)
        future = sample_points(
            fields[:, 1:].flatten(0, 1), grid, points.transpose(1, 2).flatten(0, 1)
        )
        future = future.unflatten(0, (b, t)).transpose(1, 2)
        persistence = sample_points(fields[:, 0], grid, points)
        return future, persistence, mask

    def forward(
        self, occ: Tensor, scene: Tensor, candidates: Tensor, csr_logits: Tensor
    ) -> dict[str, Tensor]:
        """Corrections for every candidate and step.

        Args:
            occ: O_0..O_T, (B, T+1, H_w, W_w).
            scene: S_0..S_T, (B, T+1, S, H_w, W_w).
            candidates: (B, K, T, 3).
            csr_logits: c^C, (B, K, T).

        Returns:
            ``p_future`` p^F, ``correction`` b, ``gain`` gamma, ``bridge_logits`` z,
            ``rho_future`` rho^F, ``rho_persistence`` rho^C, ``delta_rho``, ``delta_evidence``
            (B, K, T, d); all others (B, K, T).
        """
        future, persistence, mask = self.queries(occ, scene, candidates)
        condition = self.evidence.condition(candidates)
        both = torch.stack([future, persistence])  # one encoder pass for E^F and E^C
        e_f, e_c = self.evidence(
            both, mask.expand(2, *mask.shape), condition.expand(2, *condition.shape)
        )
        rho_f = torch.where(mask, future[..., 0], 0.0).amax(-1).float()
        rho_c = torch.where(mask, persistence[..., 0], 0.0).amax(-1).float()
        delta_e, delta_rho = (e_f - e_c).float(), rho_f - rho_c
        z = self.bridge(delta_e, delta_rho).float()
        gamma, b, p_future = incoming_risk_correction(
            csr_logits.float(), z, delta_e, delta_rho, self.config.bridge_scale
        )
        return {
            "p_future": p_future,
            "correction": b,
            "gain": gamma,
            "bridge_logits": z,
            "rho_future": rho_f,
            "rho_persistence": rho_c,
            "delta_rho": delta_rho,
            "delta_evidence": delta_e,
        }
