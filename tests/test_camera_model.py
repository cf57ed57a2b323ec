"""The camera model (``visual = "camera"``): it trains on rendered images, evaluates from images
and from its own exported features with the same selections, and refuses a wrong visual source.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from riskprep.errors import InputError
from riskworld_model.checkpoint import load_model, read_checkpoint
from riskworld_model.config import RiskWorldConfig
from riskworld_model.data import RiskCacheDataset, collate
from riskworld_model.evaluate import EvalRequest, evaluate_checkpoint
from riskworld_model.features import FeaturesRequest, export_features
from riskworld_model.losses import scorer_loss
from riskworld_model.model import RiskWorld
from riskworld_model.stages import INPUTS, STAGES
from riskworld_model.train import TrainConfig, train
from riskworld_model.visual import PrecomputedBEV

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import CAMERA_SIZE  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("camera_model")]


def _config(cache) -> RiskWorldConfig:
    return RiskWorldConfig.from_spec(cache.spec, "tiny", visual="camera", camera_size=CAMERA_SIZE)


def test_a_few_steps_reduce_the_scorer_loss_and_train_the_camera_encoder(camera_cache):
    root, cache_dir = camera_cache
    stage = STAGES["scorer"]
    ds = RiskCacheDataset(
        cache_dir, INPUTS + stage.reads, split="train", camera_root=root, camera_size=CAMERA_SIZE
    )
    torch.manual_seed(0)
    model = RiskWorld(_config(ds.cache))
    model.set_trainable(stage.prefixes(model))
    assert any(p.requires_grad for p in model.camera.parameters())
    batch = collate([ds[i] for i in range(0, 40, 10)]).to("cpu").data
    before = {n: p.detach().clone() for n, p in model.camera.named_parameters()}
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    losses = []
    for _ in range(8):
        loss, _ = scorer_loss(model(batch, until=stage.until), batch, model.config)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.9 * losses[0] and losses[-1] == min(losses), losses
    moved = [n for n, p in model.camera.named_parameters() if not torch.equal(p, before[n])]
    assert len(moved) > 0.9 * len(before)  # the encoder trains with fusion and scoring


@pytest.fixture(scope="module")
def staged(camera_cache, tmp_path_factory):
    """A camera run trained up to the scorer stage, its state then (weights and buffers), and the
    same run trained through every stage (`train` resumes exactly)."""
    root, cache_dir = camera_cache
    out = tmp_path_factory.mktemp("camera_run")
    common = dict(
        cache=cache_dir,
        out=str(out),
        steps=2,
        batch=4,
        lr=1e-3,
        workers=0,
        progress=False,
        visual="camera",
        camera_root=str(root),
        camera_size=CAMERA_SIZE,
        resume=True,
    )
    for stage in ("expert", "scorer"):
        train(TrainConfig(stage=stage, **common))
    scored = read_checkpoint(out / "model.pt")["model"]
    train(TrainConfig(**common))
    return scored, out / "model.pt"


@pytest.fixture(scope="module")
def run(staged):
    return staged[1]


def test_later_stages_change_no_parameter_and_no_buffer_of_a_frozen_module(staged):
    """Every module a stage does not train runs in eval mode: after the scorer stage, evolution
    and calibration move no weight and no BatchNorm statistic of the camera backbone (nor of any
    other module they do not train)."""
    scored, final = staged
    trained = tuple(p for s in ("evolution", "calibration") for p in STAGES[s].trains)
    after = read_checkpoint(final)["model"]
    frozen = [n for n in scored if not n.startswith(trained)]
    assert any("running_mean" in n for n in frozen if n.startswith("camera."))
    moved = [n for n in frozen if not torch.equal(after[n], scored[n])]
    assert not moved, moved[:5]
    assert any(not torch.equal(after[n], scored[n]) for n in scored if n.startswith(trained))


def test_camera_and_exported_features_give_the_same_selections(camera_cache, run, tmp_path):
    root, cache_dir = camera_cache
    summary = export_features(
        FeaturesRequest(
            cache_dir, str(run), str(tmp_path / "feats"), camera_root=str(root), split="val"
        )
    )
    model, _ = load_model(run)
    store = PrecomputedBEV(tmp_path / "feats")
    assert summary["samples"] == 40 and store.shape == (32, *model.config.visual_shape)
    assert store.extent == model.config.visual_extent
    picks = {}
    for name, visual in (("camera", "camera"), ("precomputed", f"precomputed:{tmp_path}/feats")):
        evaluate_checkpoint(
            EvalRequest(
                cache_dir,
                str(run),
                ablations=False,
                experiments=False,
                write_preds=str(tmp_path / name),
                visual=visual,
                camera_root=str(root) if name == "camera" else None,
            )
        )
        picks[name] = pq.read_table(tmp_path / name / "full.parquet").to_pydict()
    assert picks["camera"]["sample_token"] == picks["precomputed"]["sample_token"]
    a, b = (np.asarray(picks[k]["traj"], dtype=float) for k in ("camera", "precomputed"))
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_a_camera_checkpoint_without_images_is_refused_naming_the_option(camera_cache, run):
    _, cache_dir = camera_cache
    with pytest.raises(InputError, match="--camera-root"):
        evaluate_checkpoint(EvalRequest(cache_dir, str(run), ablations=False, experiments=False))
    with pytest.raises(InputError, match="exactly one"):
        EvalRequest(cache_dir, str(run), visual="camera")


def test_world_cells_outside_the_risk_grid_carry_no_target_loss():
    """A visual grid wider than the risk extent: whatever the forecast says in the cells the risk
    grid does not cover, the occupancy, flow and source / sink losses are the same."""
    from riskprep.spec import CacheSpec
    from riskworld_model.losses import evolution_loss
    from riskworld_model.model import synthetic_inputs

    spec = CacheSpec()
    g = spec.grid
    cfg = RiskWorldConfig.from_spec(
        spec,
        "tiny",
        visual="precomputed",
        visual_channels=4,
        visual_extent=(g.x_min - 16, g.x_max + 16, g.y_min, g.y_max + 16),
        visual_shape=(40, 48),
    )
    torch.manual_seed(0)
    model = RiskWorld(cfg).eval()
    inputs = synthetic_inputs(cfg, batch=2)
    t, h, w = cfg.future, g.height, g.width
    batch = {
        **inputs,
        "occ": (torch.rand(2, t + 1, h, w) < 0.1).float(),
        "flow": torch.randn(2, t, 2, h, w),
        "flow_mask": (torch.rand(2, t, h, w) < 0.1).float(),
        "source": (torch.rand(2, t, h, w) < 0.05).float(),
        "sink": (torch.rand(2, t, h, w) < 0.05).float(),
        "ego_fut_mask": torch.ones(2, t),
    }
    with torch.no_grad():
        out = model(inputs, until="forecast")
    outside = out["coverage"][0, 0] == 0
    assert 0 < outside.float().mean() < 1
    base, _ = evolution_loss(out, batch, cfg)
    noisy = dict(out)
    for key in ("occ", "flow", "source_logits", "sink_logits"):
        x = out[key].clone()
        x[..., outside] = torch.rand_like(x[..., outside]) * 0.8 + 0.1
        noisy[key] = x
    again, _ = evolution_loss(noisy, batch, cfg)
    assert torch.allclose(base, again)
    inside = dict(out, occ=torch.rand_like(out["occ"]) * 0.8 + 0.1)
    assert not torch.allclose(evolution_loss(inside, batch, cfg)[0], base)  # the test can fail


def test_a_box_seen_by_a_camera_lifts_onto_its_footprint(camera_cache):
    """On a rendered sample: the pixels of a box's colour in CAM_FRONT, lifted by `lift_splat` at
    the box's GT depth with the loaded intrinsics and camera -> planning transform, land within 2
    cells (1 m) of the box's footprint on the risk grid."""
    from riskprep.cameras import CAMERAS
    from riskprep.raster.camera import shaded_colours
    from riskprep.schema import BOX_FEATURES
    from riskprep.sources.base import CATEGORIES
    from riskprep.synthetic.cameras import CATEGORY_COLOURS
    from riskworld_model.camera import lift_splat

    root, cache_dir = camera_cache
    ds = RiskCacheDataset(
        cache_dir,
        ("fut_boxes", "fut_boxes_mask", "fut_boxes_class"),
        camera_root=root,
        camera_size=CAMERA_SIZE,
    )
    cfg = _config(ds.cache)
    grid = cfg.risk_grid
    c = CAMERAS.index("CAM_FRONT")
    f = {n: i for i, n in enumerate(BOX_FEATURES)}
    judged = []
    for i in range(0, len(ds), 7):
        item = ds[i]
        k = torch.tensor(item["cam_intrinsic"][c], dtype=torch.float64)
        t = torch.tensor(item["cam_to_plan"][c], dtype=torch.float64)
        image = torch.tensor(item["images"][c]).permute(1, 2, 0).reshape(-1, 3).double()
        for b in np.flatnonzero(item["fut_boxes_mask"][:, 0]):
            x, y, yaw, length, width = (
                float(item["fut_boxes"][b, 0, f[n]]) for n in ("x", "y", "yaw", "length", "width")
            )
            centre = torch.linalg.inv(t) @ torch.tensor(
                [x, y, -1.84 + 0.8, 1.0], dtype=torch.float64
            )
            if not 6.0 < centre[2] < 25.0:
                continue
            u, v = (k @ centre[:3] / centre[2])[:2].tolist()
            if not (0 <= u < CAMERA_SIZE[0] and 0 <= v < CAMERA_SIZE[1]):
                continue
            # the box's projected bounding rectangle (corners from the ground to 1.5 m up)
            cs, sn = np.cos(yaw), np.sin(yaw)
            corners = torch.tensor(
                [
                    [
                        x + a * cs * length / 2 - e * sn * width / 2,
                        y + a * sn * length / 2 + e * cs * width / 2,
                        z,
                        1.0,
                    ]
                    for a in (-1, 1)
                    for e in (-1, 1)
                    for z in (-1.84, -0.34)
                ],
                dtype=torch.float64,
            )
            cam = (torch.linalg.inv(t) @ corners.T)[:3]
            if (cam[2] < 0.5).any():
                continue
            uv = (k @ cam)[:2] / cam[2]
            jj, ii = torch.meshgrid(
                torch.arange(CAMERA_SIZE[0]) + 0.5,
                torch.arange(CAMERA_SIZE[1]) + 0.5,
                indexing="xy",
            )
            rect = (
                (jj >= uv[0].min())
                & (jj <= uv[0].max())
                & (ii >= uv[1].min())
                & (ii <= uv[1].max())
            ).reshape(-1)
            base = CATEGORY_COLOURS[CATEGORIES[int(item["fut_boxes_class"][b])]]
            shades = torch.tensor(shaded_colours(np.array(base, np.uint8)), dtype=torch.float64)
            near = (torch.cdist(image, shades).min(dim=1).values < 20) & rect
            mask = near.reshape(1, 1, 1, CAMERA_SIZE[1], CAMERA_SIZE[0]).float()
            if mask.sum() < 20:
                continue
            bev = lift_splat(
                mask,
                mask,
                k[None, None].float(),
                t[None, None].float(),
                torch.tensor([float(centre[2])]),
                1,
                grid,
                z_range=(-3.0, 2.0),
            )[0, 0]
            xy = grid.centres()  # (H, W, 2) cell centres
            dx, dy = xy[..., 0] - x, xy[..., 1] - y
            along = dx * np.cos(yaw) + dy * np.sin(yaw)
            across = -dx * np.sin(yaw) + dy * np.cos(yaw)
            margin = 2 * grid.res_x
            inside = (along.abs() <= length / 2 + margin) & (across.abs() <= width / 2 + margin)
            judged.append(float(bev[inside].sum() / bev.sum().clamp_min(1e-9)))
    assert len(judged) >= 20, judged
    assert min(judged) >= 0.9, sorted(judged)[:5]


def test_training_reads_a_precomputed_store(toy_cache, tmp_path):
    """``--visual precomputed:FEATS`` in training: the new model's visual grid is the store's,
    and a store that lacks a sample is an error naming its token."""
    from riskprep import RiskCache
    from riskprep.errors import UnknownSampleError
    from riskworld_model.visual import write_precomputed

    tokens = [str(t) for t in RiskCache(toy_cache).columns["token"]]
    rng = np.random.default_rng(0)
    extent = (-32.0, 32.0, -24.0, 40.0)
    write_precomputed(
        tmp_path / "feats", {t: rng.normal(size=(4, 16, 16)) for t in tokens}, extent, "float32"
    )
    cfg = dict(cache=toy_cache, stage="scorer", steps=1, batch=2, workers=0, progress=False)
    train(TrainConfig(out=str(tmp_path / "run"), visual=f"precomputed:{tmp_path}/feats", **cfg))
    model, _ = load_model(tmp_path / "run" / "model.pt")
    assert model.config.visual == "precomputed" and model.config.visual_shape == (16, 16)
    assert model.config.visual_extent == extent and model.config.visual_channels == 4
    write_precomputed(
        tmp_path / "partial", {t: rng.normal(size=(4, 16, 16)) for t in tokens[:3]}, extent
    )
    with pytest.raises(UnknownSampleError, match="no BEV features for sample token"):
        train(
            TrainConfig(out=str(tmp_path / "r2"), visual=f"precomputed:{tmp_path}/partial", **cfg)
        )
