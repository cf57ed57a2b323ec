"""Persistence-referenced intervention (PRI, paper sec. III-D: eq:incoming_risk_calibration,
eq:planning_risk_summary, eq:replacement_constraints, eq:selection_objective).

**Future-risk correction.** Each candidate k at step t queries the forecast (O_t, S_t) and a
persistence reference that repeats (O_0, S_0), at the same locations; the shared evidence encoder
(`riskworld_model.evidence`, the one CSR reads), conditioned identically on the candidate pose and
step, turns each query into E^F_{k,t}, E^C_{k,t} (width d); rho^F, rho^C are the maximum occupancy
over the valid footprint cells. `PersistenceReferencedIntervention` takes those: the incoming-risk
bridge, a GRU over the steps of the contrasts (dE, d rho), gives z_{k,t}, and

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


def incoming_risk_correction(
    csr_logits: Tensor, z: Tensor, delta_evidence: Tensor, delta_rho: Tensor, beta: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """eq:incoming_risk_calibration: the nonnegative collision-logit correction b and p^F.

    Args:
        csr_logits: c^C, (B, K, T).
        z: bridge outputs, (B, K, T).
        delta_evidence: dE = E^F - E^C, (B, K, T, d).
        delta_rho: d rho = rho^F - rho^C, (B, K, T).
        beta: beta >= 0.

    Returns:
        gamma = [softplus(z) - log 2]_+, the contrast factor tanh(|dE|_2 / sqrt d), b = beta gamma
        tanh(|dE|_2 / sqrt d) [d rho]_+ and p^F = sigmoid(c^C + b), each (B, K, T); b >= 0, so
        p^F >= sigmoid(c^C).
    """
    gamma = F.relu(F.softplus(z) - math.log(2.0))
    contrast = torch.tanh(delta_evidence.norm(dim=-1) / math.sqrt(delta_evidence.shape[-1]))
    b = beta * gamma * contrast * F.relu(delta_rho)
    return gamma, contrast, b, torch.sigmoid(csr_logits + b)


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


CONSTRAINTS = ("no_riskier", "strictly_safer", "mean_error", "prefix_errors")
"""The four rows of eq:replacement_constraints, in order (`constraint_masks`)."""


def constraint_masks(
    future_risk: Tensor, errors: Tensor, anchor: Tensor, config: RiskWorldConfig
) -> Tensor:
    """The rows of eq:replacement_constraints one by one, for every candidate (`CONSTRAINTS`):

    r^F_k <= r^F_{k_C}; some j with r^F_{k,j} + eta < r^F_{k_C,j};
    l-bar_k <= l-bar_{k_C} + delta_mean; l_k <= l_{k_C} + delta_prefix.

    Args:
        future_risk: r^F, (B, K, J).
        errors: l, (B, K, n_prefix) predicted prefix errors.
        anchor: k_C, (B,).

    Returns:
        (B, K, 4) bool.
    """
    r_a, l_a = at_candidate(future_risk, anchor)[:, None], at_candidate(errors, anchor)[:, None]
    mean, mean_a = (
        weighted_mean(errors, config.error_prefix_weights),
        weighted_mean(l_a, config.error_prefix_weights),
    )
    return torch.stack(
        [
            (future_risk <= r_a).all(-1),
            (future_risk + config.risk_margin < r_a).any(-1),
            mean <= mean_a + config.error_mean_slack,
            (errors <= l_a + config.error_prefix_slack).all(-1),
        ],
        dim=-1,
    )


def replacement_constraints(
    future_risk: Tensor, errors: Tensor, anchor: Tensor, config: RiskWorldConfig
) -> Tensor:
    """eq:replacement_constraints: which k != k_C are valid alternatives (component-wise): every
    row of `constraint_masks`.

    Returns:
        (B, K) bool, False at the anchor.
    """
    return _eligible(constraint_masks(future_risk, errors, anchor, config), anchor)


def _eligible(masks: Tensor, anchor: Tensor) -> Tensor:
    """(B, K) the candidates other than the anchor that meet every constraint of ``masks``."""
    not_anchor = torch.arange(masks.shape[1], device=masks.device)[None] != anchor[:, None]
    return not_anchor & masks.all(-1)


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
        ``selected`` (B,) long, ``triggered`` (B,) bool, ``eligible`` (B, K) bool, ``constraints``
        (B, K, 4) bool (`constraint_masks`) and ``objective`` (B, K) J_k on r^F.
    """
    objective = selection_objective(future_risk, errors, config)
    masks = constraint_masks(future_risk, errors, anchor, config)
    eligible = _eligible(masks, anchor)
    triggered = intervention_trigger(future_risk, csr_risk, b, anchor, config)
    best = objective.masked_fill(~eligible, math.inf).argmin(-1)
    selected = torch.where(triggered & eligible.any(-1), best, anchor)
    return {
        "selected": selected,
        "triggered": triggered,
        "eligible": eligible,
        "constraints": masks,
        "objective": objective,
    }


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
    """PRI's learned part: the bridge over the contrasts of the shared evidence and the correction
    b -> p^F (the evidence itself comes from `riskworld_model.evidence`)."""

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        self.config = config
        self.bridge = IncomingRiskBridge(config)

    def forward(
        self,
        evidence_future: Tensor,
        rho_future: Tensor,
        evidence_persistence: Tensor,
        rho_persistence: Tensor,
        csr_logits: Tensor,
    ) -> dict[str, Tensor]:
        """Corrections for every candidate and step.

        Args:
            evidence_future: E^F, (B, K, T, d): the shared encoder on (O_t, S_t).
            rho_future: rho^F, (B, K, T).
            evidence_persistence: E^C, (B, K, T, d): the shared encoder on (O_0, S_0).
            rho_persistence: rho^C, (B, K, T).
            csr_logits: c^C, (B, K, T).

        Returns:
            ``p_future`` p^F, ``correction`` b, ``gain`` gamma, ``contrast`` tanh(|dE| / sqrt d),
            ``bridge_logits`` z, ``rho_future`` rho^F, ``rho_persistence`` rho^C, ``delta_rho``,
            ``delta_evidence`` (B, K, T, d); all others (B, K, T).
        """
        delta_e = (evidence_future - evidence_persistence).float()
        delta_rho = rho_future - rho_persistence
        z = self.bridge(delta_e, delta_rho).float()
        gamma, contrast, b, p_future = incoming_risk_correction(
            csr_logits.float(), z, delta_e, delta_rho, self.config.bridge_scale
        )
        return {
            "p_future": p_future,
            "correction": b,
            "gain": gamma,
            "contrast": contrast,
            "bridge_logits": z,
            "rho_future": rho_future,
            "rho_persistence": rho_persistence,
            "delta_rho": delta_rho,
            "delta_evidence": delta_e,
        }
