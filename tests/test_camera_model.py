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
from riskworld_model.checkpoint import load_model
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
def run(camera_cache, tmp_path_factory):
    root, cache_dir = camera_cache
    out = tmp_path_factory.mktemp("camera_run")
    train(
        TrainConfig(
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
        )
    )
    return out / "model.pt"


def test_camera_and_exported_features_give_the_same_selections(camera_cache, run, tmp_path):
    root, cache_dir = camera_cache
    summary = export_features(
        FeaturesRequest(cache_dir, str(run), str(tmp_path / "feats"), camera_root=str(root))
    )
    model, _ = load_model(run)
    store = PrecomputedBEV(tmp_path / "feats")
    assert summary["samples"] == 160 and store.shape == (32, *model.config.visual_shape)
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
