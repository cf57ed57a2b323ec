"""PRI's equations on hand-built tensors: correction, risk summaries, trigger, eligibility,
selection."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from riskprep.spec import CacheSpec
from riskworld_model.config import RiskWorldConfig
from riskworld_model.intervention import (
    anchor_index,
    constrained_replacement,
    incoming_risk_correction,
    intervention_trigger,
    planning_risk_summary,
    replacement_constraints,
    selection_objective,
)

# eta 0.02, tau (0.1, 0.15, 0.2, 0.25), slacks 0.15 / 0.3 m
CFG = RiskWorldConfig.from_spec(CacheSpec(), "tiny")


def test_correction_hand_value():
    c = torch.tensor([[[-1.0]]])
    z = torch.tensor([[[2.0]]])
    d_e = torch.tensor([[[[3.0, 4.0]]]])  # |dE| = 5, d = 2
    d_rho = torch.tensor([[[0.5]]])
    gamma, _, b, p_f = incoming_risk_correction(c, z, d_e, d_rho, beta=2.0)
    gamma_ref = math.log1p(math.exp(2.0)) - math.log(2.0)
    b_ref = 2.0 * gamma_ref * math.tanh(5.0 / math.sqrt(2.0)) * 0.5
    assert abs(gamma.item() - gamma_ref) < 1e-6
    assert abs(b.item() - b_ref) < 1e-5
    assert abs(p_f.item() - 1 / (1 + math.exp(-(-1.0 + b_ref)))) < 1e-6


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), beta=st.floats(0.0, 50.0), scale=st.floats(0.01, 20.0))
def test_correction_is_nonnegative_and_needs_an_occupancy_increase(seed, beta, scale):
    g = torch.Generator().manual_seed(seed)
    c = scale * torch.randn(2, 5, 6, generator=g)
    z = scale * torch.randn(2, 5, 6, generator=g)
    d_e = scale * torch.randn(2, 5, 6, 8, generator=g)
    d_rho = torch.rand(2, 5, 6, generator=g) * 2 - 1
    d_rho[0, 0] = 0.0
    gamma, _, b, p_f = incoming_risk_correction(c, z, d_e, d_rho, beta)
    assert (gamma >= 0).all() and (b >= 0).all()
    assert (p_f >= torch.sigmoid(c)).all()
    assert (b[d_rho <= 0] == 0).all()
    assert (b[z <= 0] == 0).all()  # softplus(z) <= log 2 for z <= 0: no gain


def test_risk_summary_hand_values():
    p = torch.tensor([[[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]]])
    r = planning_risk_summary(p, (2, 4, 6))
    torch.testing.assert_close(r, torch.tensor([[[0.15, 0.25, 0.35, 1 - 0.5 * 0.4]]]))
    # step labels
    y = torch.tensor([[[0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]])
    labels = planning_risk_summary(y, (2, 4, 6), "max")
    torch.testing.assert_close(labels, torch.tensor([[[1.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]]]))
    with pytest.raises(ValueError, match="reduce"):
        planning_risk_summary(p, (2, 4, 6), "sum")


def test_objective_and_anchor_hand_values():
    risk = torch.tensor([[[0.1, 0.2, 0.3, 0.4], [0.0, 0.0, 0.0, 0.05]]])
    errors = torch.tensor([[[0.3, 0.6, 0.9], [1.0, 2.0, 3.0]]])
    j = selection_objective(risk, errors, CFG)
    torch.testing.assert_close(j, torch.tensor([[0.4 + 0.2 + 0.6, 0.05 + 0.0 + 2.0]]))
    assert anchor_index(risk, errors, CFG).tolist() == [0]
    weighted = CFG.replace(
        risk_prefix_weights=(1.0, 0.0, 0.0),
        error_prefix_weights=(0.0, 0.0, 1.0),
        objective_max_weight=0.0,
    )
    torch.testing.assert_close(
        selection_objective(risk, errors, weighted), torch.tensor([[0.1 + 0.9, 0.0 + 3.0]])
    )


HAND = CFG.replace(error_mean_slack=0.15, error_prefix_slack=0.3)
"""The slacks delta_mean = 0.15 m, delta_prefix = 0.3 m the hand-built case is laid out for."""


def _case():
    """Anchor 0 plus five alternatives, each violating one constraint except 2 and 6."""
    r_f = torch.tensor(
        [
            [
                [0.50, 0.50, 0.50, 0.50],  # 0 anchor
                [0.10, 0.10, 0.10, 0.10],  # 1 safer, but mean error + 0.2 > delta_mean
                [0.40, 0.50, 0.50, 0.50],  # 2 eligible: no component worse, one better by > eta
                [0.10, 0.10, 0.10, 0.55],  # 3 worse tail: not component-wise <=
                [0.49, 0.49, 0.49, 0.49],  # 4 better by less than eta everywhere
                [0.10, 0.10, 0.10, 0.10],  # 5 3 s prefix error + 0.35 > delta_prefix, mean fine
                [0.30, 0.30, 0.30, 0.30],  # 6 eligible, lower J than 2
            ]
        ]
    )
    errors = torch.tensor(
        [
            [
                [0.30, 0.60, 1.00],
                [0.50, 0.80, 1.20],
                [0.30, 0.60, 1.00],
                [0.30, 0.60, 1.00],
                [0.30, 0.60, 1.00],
                [0.00, 0.00, 1.35],
                [0.35, 0.65, 1.05],
            ]
        ]
    )
    return r_f, errors


def test_eligibility_hand_built():
    r_f, errors = _case()
    eligible = replacement_constraints(r_f, errors, torch.tensor([0]), HAND)
    assert eligible.tolist() == [[False, False, True, False, False, False, True]]


def test_selection_replaces_with_least_objective_eligible():
    r_f, errors = _case()
    r_c = r_f.clone()
    # the anchor's future risk exceeds CSR's by 0.1 > eta
    r_c[0, 0] = torch.tensor([0.40, 0.40, 0.40, 0.40])
    b = torch.zeros(1, 7, 6)
    b[0, 0, 3] = 0.7
    out = constrained_replacement(r_f, r_c, errors, b, torch.tensor([0]), HAND)
    assert out["triggered"].tolist() == [True]
    assert out["selected"].tolist() == [6]
    # without 6 the next best eligible is 2
    r_f2, r_c2, err2 = r_f[:, :6], r_c[:, :6], errors[:, :6]
    assert constrained_replacement(r_f2, r_c2, err2, b[:, :6], torch.tensor([0]), HAND)[
        "selected"
    ].tolist() == [2]


def test_anchor_kept_without_trigger_or_eligible_alternative():
    r_f, errors = _case()
    anchor = torch.tensor([0])
    b = torch.zeros(1, 7, 6)
    b[0, 0, 3] = 0.7
    # no component exceeds: r^F == r^C at the anchor and no threshold is crossed
    out = constrained_replacement(r_f, r_f.clone(), errors, b, anchor, HAND)
    assert out["triggered"].tolist() == [False] and out["selected"].tolist() == [0]
    # risk rises, but the anchor's correction is zero at every step
    r_c = r_f.clone()
    r_c[0, 0] = 0.4
    out = constrained_replacement(r_f, r_c, errors, torch.zeros(1, 7, 6), anchor, HAND)
    assert out["triggered"].tolist() == [False] and out["selected"].tolist() == [0]
    # triggered, but nothing is eligible
    keep = [0, 1, 3, 4, 5]
    out = constrained_replacement(
        r_f[:, keep], r_c[:, keep], errors[:, keep], b[:, :5], anchor, HAND
    )
    assert (
        out["triggered"].tolist() == [True]
        and not out["eligible"].any()
        and out["selected"].tolist() == [0]
    )


def test_trigger_threshold_crossing():
    """r^C <= tau_j < r^F triggers even when the rise is below eta."""
    anchor = torch.tensor([0, 0])
    b = torch.ones(2, 1, 6)
    r_c = torch.tensor([[[0.09, 0.0, 0.0, 0.0]], [[0.11, 0.0, 0.0, 0.0]]])
    # +0.015 < eta; only row 0 crosses tau_1 = 0.1
    r_f = torch.tensor([[[0.105, 0.0, 0.0, 0.0]], [[0.125, 0.0, 0.0, 0.0]]])
    assert intervention_trigger(r_f, r_c, b, anchor, CFG).tolist() == [True, False]
