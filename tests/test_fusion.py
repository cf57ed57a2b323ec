"""Risk-visual fusion (eq:visual_risk_residual, eq:risk_visual_fusion) and the precomputed BEV
store."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from riskprep.spec import CacheSpec, GridSpec
from riskworld_model.config import RiskWorldConfig
from riskworld_model.fusion import RiskVisualFusion
from riskworld_model.grid import resample
from riskworld_model.model import RiskWorld, synthetic_inputs
from riskworld_model.visual import PrecomputedBEV, write_precomputed

# 32 x 32
SPEC = CacheSpec(grid=GridSpec(resolution=1.0, x_min=-16.0, x_max=16.0, y_min=-12.0, y_max=20.0))
BASE = RiskWorldConfig.from_spec(SPEC, "tiny")  # feature grid 16 x 16 at 2 m


def _visual(extent, shape, channels=5) -> RiskWorldConfig:
    return BASE.replace(
        visual="precomputed", visual_channels=channels, visual_extent=extent, visual_shape=shape
    )


def _risk(config: RiskWorldConfig, seed: int = 0) -> torch.Tensor:
    g = config.feature_grid
    return torch.randn(
        2, config.world_width, g.height, g.width, generator=torch.Generator().manual_seed(seed)
    )


def test_none_is_identity():
    torch.manual_seed(0)
    fusion = RiskVisualFusion(BASE)
    risk = _risk(BASE)
    world, r, coverage = fusion(risk, None)
    assert torch.equal(world, risk) and torch.equal(r, risk)
    assert coverage.shape == (1, 1, 16, 16) and bool((coverage == 1).all())
    with pytest.raises(ValueError, match="visual='none'"):
        fusion(risk, torch.zeros(2, 5, 16, 16))


def _fuse(extent: tuple[float, float, float, float]):
    """Fusion of seeded risk and visual features on a 16 x 16 visual grid over ``extent``:
    (config, risk, world, resampled risk R, coverage M, residual delta)."""
    torch.manual_seed(0)
    cfg = _visual(extent, (16, 16))
    fusion = RiskVisualFusion(cfg)
    risk = _risk(cfg)
    visual = torch.randn(2, 5, 16, 16, generator=torch.Generator().manual_seed(1))
    world, r, coverage = fusion(risk, visual)
    delta = fusion.visual_risk_residual(fusion.visual_proj(visual), r, coverage)
    return cfg, risk, world, r, coverage, delta


def test_identical_grid_resamples_to_identity_and_applies_gain():
    cfg, risk, world, r, coverage, delta = _fuse((-16.0, 16.0, -12.0, 20.0))
    torch.testing.assert_close(r, risk, rtol=0, atol=1e-6)
    assert bool((coverage == 1).all())
    torch.testing.assert_close(world, r + cfg.fusion_gain * delta)
    assert (world - r).abs().max() > 0


def test_shifted_visual_grid_reads_the_risk_grid_by_the_frame_transform():
    """A visual grid one feature cell (2 m) to the right: column j reads risk column j + 1; the last
    column is outside the risk grid (M = 0, R = 0, the full residual applies)."""
    cfg, risk, world, r, coverage, delta = _fuse((-14.0, 18.0, -12.0, 20.0))
    torch.testing.assert_close(r[..., :-1], risk[..., 1:], rtol=0, atol=1e-6)
    assert r[..., -1].abs().max() == 0
    assert coverage[..., :-1].min() == 1 and coverage[..., -1].max() == 0
    torch.testing.assert_close(world[..., -1], delta[..., -1])
    torch.testing.assert_close(world[..., :-1], r[..., :-1] + cfg.fusion_gain * delta[..., :-1])


def test_resample_onto_a_finer_grid_is_bilinear_in_metres():
    src = BASE.feature_grid
    x = src.centres().permute(2, 0, 1)[None]  # the metric x, y of each cell: linear fields
    dst = BASE.risk_grid.strided(1)
    out, coverage = resample(x, src, dst)
    interior = (slice(None), slice(None), slice(1, -1), slice(1, -1))
    torch.testing.assert_close(
        out[interior], dst.centres().permute(2, 0, 1)[None][interior], rtol=0, atol=1e-5
    )
    assert bool((coverage == 1).all())


def test_model_runs_on_a_larger_visual_grid():
    torch.manual_seed(0)
    cfg = _visual((-20.0, 20.0, -16.0, 24.0), (20, 16))  # 2.5 m x 2 m cells, beyond the risk grid
    model = RiskWorld(cfg)
    out = model(synthetic_inputs(cfg, batch=2, candidates=3))
    assert out["occ"].shape == (2, cfg.future + 1, 20, 16) and out["world"].shape == (
        2,
        cfg.world_width,
        20,
        16,
    )
    m = out["coverage"][0, 0]
    # columns at x = -18.75 and 18.75 m lie outside
    assert m[:, 0].max() == 0 and m[:, -1].max() == 0 and m[8, 8] == 1
    with pytest.raises(ValueError, match="visual"):
        model(synthetic_inputs(BASE, batch=2, candidates=3))


def test_precomputed_store_round_trip(tmp_path):
    extent = (-20.0, 20.0, -16.0, 24.0)
    feats = {
        f"tok{i}": np.random.default_rng(i).standard_normal((5, 20, 16)).astype(np.float32)
        for i in range(3)
    }
    write_precomputed(tmp_path / "bev.zarr", feats, extent)
    store = PrecomputedBEV(tmp_path / "bev.zarr")
    assert store.extent == extent and store.shape == (5, 20, 16)
    assert store.config_overrides() == dict(
        visual="precomputed", visual_channels=5, visual_extent=extent, visual_shape=(20, 16)
    )
    batch = store.load(["tok2", "tok0"])
    np.testing.assert_allclose(
        batch.numpy(), np.stack([feats["tok2"], feats["tok0"]]).astype(np.float16), rtol=0, atol=0
    )
    assert "tok1" in store and "nope" not in store
    with pytest.raises(KeyError, match="nope"):
        store["nope"]
    cfg = RiskWorldConfig.from_spec(SPEC, "tiny", **store.config_overrides())
    assert cfg.world_grid == store.grid


def test_precomputed_store_rejects_bad_attributes(tmp_path):
    with pytest.raises(FileNotFoundError):
        PrecomputedBEV(tmp_path / "missing.zarr")
    write_precomputed(tmp_path / "bev.zarr", {"a": np.zeros((2, 4, 4))}, (0.0, 8.0, 0.0, 8.0))
    meta = tmp_path / "bev.zarr" / "zarr.json"
    doc = json.loads(meta.read_text())
    del doc["attributes"]["extent"]
    meta.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="extent"):
        PrecomputedBEV(tmp_path / "bev.zarr")
