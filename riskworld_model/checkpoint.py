"""Checkpoints: plain dicts of tensors and JSON-compatible values, loaded with ``weights_only=True``.

A checkpoint (``torch.save`` of a dict) holds:

* ``model``: the `RiskWorld` state dict;
* ``config``: the `RiskWorldConfig` as a plain dict (`config_from_dict` rebuilds it);
* ``optimizer``, ``rng``: the optimizer state dict of the stage in progress and torch's RNG state
  (training checkpoints only);
* ``stage``, ``step``: where training stands (``step`` = optimizer steps done in that stage);
  ``done``: steps done per stage;
* ``train``: the training settings (`riskworld_model.train.TrainConfig` as a dict);
* ``cache``: the manifest hash and codebook hash of the cache it trained on.

Nothing else: ``torch.load(path, weights_only=True)`` refuses arbitrary objects, so loading a
checkpoint never runs pickled code.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch

from riskworld_model.config import RiskWorldConfig
from riskworld_model.model import RiskWorld


def config_to_dict(config: RiskWorldConfig) -> dict[str, Any]:
    """A JSON-compatible dict of the config (tuples become lists)."""
    return {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config)}


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def config_from_dict(data: dict[str, Any]) -> RiskWorldConfig:
    """Rebuild a `RiskWorldConfig` from `config_to_dict` output (lists become tuples)."""
    names = {f.name for f in dataclasses.fields(RiskWorldConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"checkpoint config has unknown field '{unknown[0]}'")
    return RiskWorldConfig(**{k: _tuples(v) for k, v in data.items()})


def _tuples(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write ``payload`` atomically (temporary file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict, loaded with ``weights_only=True``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    return torch.load(path, map_location=device, weights_only=True)


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[RiskWorld, dict[str, Any]]:
    """The model of a checkpoint (in eval mode, on ``device``) and the checkpoint dict."""
    ckpt = read_checkpoint(path, device)
    model = RiskWorld(config_from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), ckpt
