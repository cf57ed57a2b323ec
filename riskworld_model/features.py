"""``riskworld features``: a camera model's BEV features of every sample, as a precomputed store.

The camera encoder of a ``visual = "camera"`` checkpoint runs over the cache's samples (images
from the dataroot or from the cache) and its BEV features (C_v, H_v, W_v), on the model's visual
grid in the planning frame, are written by sample token (`riskworld_model.visual.
write_precomputed`). ``riskworld train`` / ``eval`` ``--visual precomputed:FEATS`` then read them;
evaluating the same checkpoint on its exported features (float32) selects what it selects on the
images. The same layout takes an external GeoBEV export (see `riskworld_model.visual`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import torch

from riskprep.errors import CheckpointError
from riskworld_model.checkpoint import load_model
from riskworld_model.data import RiskCacheDataset, collate
from riskworld_model.visual import VisualSource, write_precomputed


@dataclass(frozen=True)
class FeaturesRequest:
    """One export.

    Attributes:
        cache: the risk cache.
        ckpt: a ``visual = "camera"`` checkpoint.
        out: the store folder to write (overwritten).
        camera_root, stored_images: where the images come from (`VisualSource`).
        split: only this split (None: every sample).
        batch: samples per encoder pass. device: torch device. dtype: stored dtype.
    """

    cache: str
    ckpt: str
    out: str
    camera_root: str | None = None
    stored_images: bool = False
    split: str | None = None
    batch: int = 8
    device: str = "cpu"
    dtype: str = "float32"


def export_features(req: FeaturesRequest) -> dict[str, Any]:
    """Write the store; returns a summary (samples, shape, extent, seconds)."""
    t0 = time.perf_counter()
    model, _ = load_model(req.ckpt, req.device)
    cfg = model.config
    if cfg.visual != "camera":
        raise CheckpointError(f"{req.ckpt}: visual={cfg.visual!r}, not a camera model")
    source = VisualSource("camera", camera_root=req.camera_root, stored_images=req.stored_images)
    # the images are all the encoder reads; one tiny array stands for "no cache array"
    dataset = RiskCacheDataset(
        req.cache, ("command",), split=req.split, **source.dataset_kwargs(cfg)
    )
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=req.batch, shuffle=False, collate_fn=collate
    )
    tokens = dataset.cache.columns["token"]

    def features():
        with torch.no_grad():
            for batch in loader:
                b = batch.to(req.device)
                bev = model.camera(b["images"], b["cam_intrinsic"], b["cam_to_plan"])
                for row, f in zip(b["row"].tolist(), bev.float().cpu().numpy(), strict=True):
                    yield str(tokens[row]), f

    n = write_precomputed(req.out, features(), cfg.visual_extent, req.dtype)
    return {
        "out": req.out,
        "samples": n,
        "shape": [cfg.visual_channels, *cfg.visual_shape],
        "extent": list(cfg.visual_extent),
        "seconds": round(time.perf_counter() - t0, 2),
    }
