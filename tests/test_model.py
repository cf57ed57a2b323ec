"""The wired RiskWorld network (tiny size, mini spec, CPU): shared rollout, correction property,
calibration stage, determinism and the inference switches."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from riskprep.spec import CacheSpec, load_spec
from riskworld_model.config import RiskWorldConfig
from riskworld_model.evidence import EvidenceEncoder
from riskworld_model.model import EXPERT_INPUTS, RiskWorld, synthetic_inputs
from riskworld_model.stages import STAGES

ROOT = Path(__file__).resolve().parents[1]
CFG = RiskWorldConfig.from_spec(load_spec(ROOT / "cache_specs" / "mini.toml"), "tiny")
WORLD_KEYS = (
    "risk_features",
    "world",
    "coverage",
    "risk_fut_logits",
    "occ",
    "occ0_logits",
    "scene",
    "flow",
    "source_logits",
    "sink_logits",
)


def build(
    seed: int = 0, config: RiskWorldConfig = CFG, bridge_bias: float | None = 3.0
) -> RiskWorld:
    """A model with seeded weights; a positive bridge bias makes gamma > 0 so corrections can
    fire."""
    torch.manual_seed(seed)
    model = RiskWorld(config)
    if bridge_bias is not None:
        with torch.no_grad():
            model.intervention.bridge.head.bias.fill_(bridge_bias)
    return model


@pytest.fixture(scope="module")
def model() -> RiskWorld:
    return build()


@pytest.fixture(scope="module")
def inputs() -> dict[str, torch.Tensor]:
    return synthetic_inputs(CFG, batch=3, candidates=24, seed=0)


@pytest.fixture(scope="module")
def full(model, inputs) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        return model(inputs)


def test_config_from_spec():
    assert (CFG.grid_height, CFG.grid_width, CFG.history, CFG.future, CFG.candidates) == (
        64,
        64,
        4,
        6,
        12,
    )
    assert CFG.occupancy_channel == 1 and CFG.prefix_steps == (2, 4, 6) and CFG.risk_components == 4
    assert (CFG.token_grid.height, CFG.world_grid.height, CFG.world_grid.res_x) == (16, 32, 2.0)
    paper = RiskWorldConfig.from_spec(CacheSpec(), "paper")
    assert (paper.token_grid.width, paper.world_grid.width, paper.world_grid.res_x) == (32, 64, 1.0)
    assert RiskWorldConfig.from_spec(CacheSpec(), "tiny", bridge_scale=5.0).bridge_scale == 5.0
    with pytest.raises(TypeError):
        RiskWorldConfig.from_spec(CacheSpec(), "tiny", no_such_field=1)
    with pytest.raises(ValueError, match="size"):
        RiskWorldConfig.from_spec(CacheSpec(), "huge")
    with pytest.raises(ValueError, match="fusion_gain"):
        CFG.replace(fusion_gain=1.0)
    with pytest.raises(ValueError, match="precomputed"):
        CFG.replace(visual="precomputed")


def test_output_shapes(full):
    b, k, t = 3, 24, CFG.future
    assert full["selected"].shape == full["anchor"].shape == (b,)
    for key in ("bcs_logits", "csr_logits", "p_csr", "p_future", "correction", "delta_rho"):
        assert full[key].shape == (b, k, t), key
    assert full["pred_errors"].shape == (b, k, 3) and full["risk_future"].shape == (b, k, 4)
    assert full["occ"].shape == (b, t + 1, 32, 32) and full["flow"].shape == (b, t, 2, 32, 32)
    assert full["scene"].shape == (b, t + 1, CFG.scene_width, 32, 32)
    assert full["risk_fut_logits"].shape == (b, t, CFG.future_risk_channels, 64, 64)
    occ = full["occ"][:, 1:]
    assert occ.min() >= CFG.occupancy_eps and occ.max() <= 1 - CFG.occupancy_eps
    assert full["flow"].abs().max() <= CFG.flow_scale
    # values against a numpy reference: p^C = sigmoid(c^C), and eq:planning_risk_summary over it
    torch.testing.assert_close(full["p_csr"], torch.sigmoid(full["csr_logits"]))
    p = full["p_csr"].double().numpy()
    n = CFG.prefix_steps
    ref = np.stack(
        [
            p[..., : n[0]].mean(-1),
            p[..., : n[1]].mean(-1),
            p[..., : n[2]].mean(-1),
            1 - (1 - p[..., -2]) * (1 - p[..., -1]),
        ],
        -1,
    )
    np.testing.assert_allclose(full["risk_csr"].numpy(), ref, atol=1e-6)


def test_rollout_runs_once_for_any_k_and_is_shared(model, inputs, full):
    calls: list[int] = []
    hook = model.evolution.register_forward_hook(lambda *_: calls.append(1))
    try:
        with torch.no_grad():
            out24 = model(inputs)
            assert len(calls) == 1
            out1 = model({**inputs, "candidates": inputs["candidates"][:, :1]})
            assert len(calls) == 2
    finally:
        hook.remove()
    for key in WORLD_KEYS:
        assert torch.equal(out1[key], out24[key]), key
        assert torch.equal(out24[key], full[key]), key
    # each candidate is scored on its own: candidate 0's scores do not depend on the other 23
    for key in ("bcs_logits", "csr_logits", "pred_errors", "p_future", "correction"):
        torch.testing.assert_close(out1[key], out24[key][:, :1], rtol=0, atol=1e-5)
    assert out1["selected"].eq(0).all() and out1["anchor"].eq(0).all()


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), bias=st.floats(-3.0, 3.0), beta=st.floats(0.0, 20.0))
def test_p_future_never_below_p_csr(seed, bias, beta):
    model = build(seed, CFG.replace(bridge_scale=beta), bridge_bias=bias)
    with torch.no_grad():
        out = model(synthetic_inputs(CFG, batch=2, candidates=5, seed=seed))
    assert (out["p_future"] >= out["p_csr"]).all()
    assert (out["correction"] >= 0).all()
    assert (out["correction"][out["delta_rho"] <= 0] == 0).all()
    torch.testing.assert_close(
        out["p_future"], torch.sigmoid(out["csr_logits"] + out["correction"])
    )


def test_correction_fires_where_occupancy_rises(full):
    """The property above is not vacuous: with gamma > 0 some corrections are positive, all on
    d rho > 0."""
    b = full["correction"]
    assert (b > 0).any()
    assert (full["delta_rho"][b > 0] > 0).all() and (full["gain"][b > 0] > 0).all()


def test_calibration_stage_trains_only_the_bridge(inputs):
    model = build()
    model.set_trainable(STAGES["calibration"].trains)
    out = model(inputs)
    assert not out["delta_evidence"].requires_grad and not out["delta_rho"].requires_grad
    loss = sum(v.float().mean() for v in out.values() if v.requires_grad)
    loss.backward()
    for name, p in model.named_parameters():
        if name.startswith("intervention.bridge."):
            assert p.requires_grad and p.grad is not None and p.grad.abs().sum() > 0, name
        else:
            assert not p.requires_grad and p.grad is None, name
    model.set_trainable(("",))
    assert all(p.requires_grad for p in model.parameters())
    again = model(inputs)  # trained end to end, the contrasts carry gradients again
    assert again["delta_evidence"].requires_grad and again["delta_rho"].requires_grad
    with pytest.raises(ValueError, match="nope"):
        model.set_trainable(("nope.",))


def test_every_parameter_is_wired(inputs):
    model = build()
    out = model(inputs)
    sum(v.float().mean() for v in out.values() if v.requires_grad).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert missing == []


def test_outputs_deterministic_under_seed(inputs, full):
    with torch.no_grad():
        again = build()(inputs)
    assert again.keys() == full.keys()
    for key in full:
        assert torch.equal(again[key], full[key]), key


def test_csr_variant_returns_the_anchor_and_nothing_else_changes(inputs):
    model = build(0, CFG.replace(bridge_scale=30.0))  # strong corrections: PRI replaces some anchor
    with torch.no_grad():
        full = model(inputs)
        out = model(inputs, variant="csr")
    assert (full["selected"] != full["anchor"]).any()  # else the CSR switch would be untested
    assert torch.equal(out["selected"], full["anchor"])
    for key in full:
        if key != "selected":
            assert torch.equal(out[key], full[key]), key


def test_no_transport_equals_an_explicit_zero_flow_rollout(model, inputs, full):
    zero_flow = copy.deepcopy(model)
    with torch.no_grad():
        zero_flow.evolution.flow[-1].weight.zero_()
        zero_flow.evolution.flow[-1].bias.zero_()
        out = model(inputs, variant="no_transport")
        ref = zero_flow(inputs)
    assert out["flow"].abs().max() == 0 and full["flow"].abs().max() > 0
    for key in out:
        assert torch.equal(out[key], ref[key]), key
    for key in (
        "risk_features",
        "world",
        "risk_fut_logits",
        "occ0_logits",
        "bcs_logits",
        "csr_logits",
        "pred_errors",
        "anchor",
    ):
        assert torch.equal(out[key], full[key]), key
    assert torch.equal(out["occ"][:, 0], full["occ"][:, 0]) and torch.equal(
        out["scene"][:, 0], full["scene"][:, 0]
    )
    assert not torch.allclose(out["occ"][:, 1:], full["occ"][:, 1:])


def test_zeroed_risk_features(model, inputs, full):
    with torch.no_grad():
        out = model(inputs, risk_features="zero")
    # visual none: W0 = R
    assert out["risk_features"].abs().max() == 0 and out["world"].abs().max() == 0
    # the reconstruction head is not perturbed
    assert torch.equal(out["risk_fut_logits"], full["risk_fut_logits"])
    assert not torch.allclose(out["bcs_logits"], full["bcs_logits"])


def test_shuffled_risk_features_come_from_the_donor_samples_only(model, inputs, full):
    rolled = {key: inputs[key].roll(1, dims=0) for key in EXPERT_INPUTS}
    with torch.no_grad():
        out = model(inputs, risk_features="shuffle", donor=rolled)
        own = model(
            inputs, risk_features="shuffle", donor={key: inputs[key] for key in EXPERT_INPUTS}
        )
    torch.testing.assert_close(out["risk_features"], full["risk_features"].roll(1, dims=0))
    assert torch.equal(out["risk_fut_logits"], full["risk_fut_logits"])
    for key in ("occ", "scene", "flow"):  # sample 0 now evolves sample 2's world
        torch.testing.assert_close(out[key], full[key].roll(1, dims=0), rtol=1e-4, atol=1e-4)
    assert not torch.allclose(out["bcs_logits"], full["bcs_logits"])
    # CSR still reads its own frame
    assert not torch.allclose(out["csr_logits"], full["csr_logits"].roll(1, dims=0))
    for key in full:  # a sample that donates to itself is the normal pass: nothing else was swapped
        torch.testing.assert_close(own[key], full[key], rtol=0, atol=0, msg=key)
    with pytest.raises(ValueError, match="donor"):
        model(inputs, risk_features="shuffle")
    with pytest.raises(ValueError, match="donor"):
        model(inputs, donor=rolled)


def test_inputs_are_checked(model, inputs):
    with pytest.raises(ValueError, match="command"):
        model({k: v for k, v in inputs.items() if k != "command"})
    with pytest.raises(ValueError, match="risk_hist"):
        model({**inputs, "risk_hist": inputs["risk_hist"][..., :32]})
    with pytest.raises(ValueError, match="candidates"):
        model({**inputs, "candidates": inputs["candidates"][:, :, :3]})
    with pytest.raises(ValueError, match="variant"):
        model(inputs, variant="oracle")


def test_bf16_autocast_keeps_occupancy_and_probabilities_in_float32(model, inputs, full):
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(inputs)
    for key in ("occ", "flow", "p_csr", "p_future", "correction", "risk_future"):
        assert out[key].dtype == torch.float32 and torch.isfinite(out[key]).all(), key
    occ = out["occ"][:, 1:]
    assert occ.min() >= CFG.occupancy_eps and occ.max() <= 1 - CFG.occupancy_eps
    assert (out["p_future"] >= out["p_csr"]).all()
    assert (out["occ"] - full["occ"]).abs().mean() < 0.01  # bf16 stays close to fp32 on average


def test_early_stops_return_what_the_full_forward_returns(model, inputs, full):
    with torch.no_grad():
        scores = model(inputs, until="scores")
        reconstruction = model(inputs, until="reconstruction")
        forecast = model(inputs, until="forecast")
    assert set(reconstruction) == {"risk_fut_logits"}
    assert torch.equal(reconstruction["risk_fut_logits"], full["risk_fut_logits"])
    assert {"bcs_logits", "csr_logits", "pred_errors", "occ0_logits", "world"} <= set(
        scores
    ) and "occ" not in scores
    assert set(forecast) == set(WORLD_KEYS)
    for key in [*scores, *forecast]:
        assert torch.equal({**scores, **forecast}[key], full[key]), key
    with pytest.raises(ValueError, match="until"):
        model(inputs, until="world")


@pytest.mark.parametrize("seed", range(4))
def test_a_fresh_bridge_has_a_live_gain(seed, inputs):
    """gamma = [softplus(z) - log 2]_+ has no gradient where z <= 0: at init z must be positive."""
    model = build(seed, bridge_bias=None)  # the model's own initialization
    model.set_trainable(STAGES["calibration"].trains)
    out = model(inputs)
    live = out["gain"] > 0
    assert live.float().mean() > 0.9
    out["correction"].sum().backward()
    assert model.intervention.bridge.head.bias.grad.abs() > 0


@pytest.mark.parametrize("mode", ["shared", "random"])
def test_one_evidence_encoder_is_read_by_csr_and_pri(inputs, mode):
    """One `EvidenceEncoder` in the model: with shared evidence, CSR's scores and PRI's contrasts
    both move when its weights do (the same weights); with random evidence only PRI reads it, and
    the scorer stage leaves it at its initialization."""
    model = build(0, CFG.replace(evidence=mode))
    encoders = [name for name, m in model.named_modules() if isinstance(m, EvidenceEncoder)]
    assert encoders == ["evidence"]
    with torch.no_grad():
        before = model(inputs)
        for p in model.evidence.parameters():
            p.add_(0.05 * torch.randn_like(p))
        after = model(inputs)
    assert not torch.equal(after["delta_evidence"], before["delta_evidence"])
    assert torch.equal(after["csr_logits"], before["csr_logits"]) == (mode == "random")
    prefixes = STAGES["scorer"].prefixes(model)
    assert ("evidence." in prefixes) == (mode == "shared")
    assert not any("evidence." in s.prefixes(model) for n, s in STAGES.items() if n != "scorer")
