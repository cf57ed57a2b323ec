"""Checkpoints: plain dicts of tensors and JSON-compatible values, loaded with
``weights_only=True``.

A checkpoint (``torch.save`` of a dict) holds:

* ``model``: the `RiskWorld` state dict;
* ``config``: the `RiskWorldConfig` as a plain dict (`config_from_dict` rebuilds it);
* ``optimizer``, ``rng``: the optimizer state dict of the stage in progress and torch's RNG state
  (training checkpoints only);
* ``stage``, ``step``: where training stands (``step`` = optimizer steps done in that stage);
  ``done``: steps done per stage;
* ``train``: the training settings (`riskworld_model.train.TrainConfig` as a dict);
* ``cache``: `cache_identity` of the cache it trained on (hash12, codebook hash, content and
  extractor versions).

Nothing else: ``torch.load(path, weights_only=True)`` refuses arbitrary objects, so loading a
checkpoint never runs pickled code. Any file that is not such a checkpoint (truncated, another
format, a pickle renamed ``.pt``, a state dict of another model) raises `CheckpointError` naming it.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch

from riskprep.errors import CheckpointError, RiskprepError
from riskprep.store.reader import RiskCache
from riskworld_model.config import RiskWorldConfig
from riskworld_model.model import RiskWorld
from riskworld_model.weights import load_weights_only


def config_to_dict(config: RiskWorldConfig) -> dict[str, Any]:
    """A JSON-compatible dict of the config (tuples become lists)."""
    return {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config)}


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def config_from_dict(data: dict[str, Any]) -> RiskWorldConfig:
    """Rebuild a `RiskWorldConfig` from `config_to_dict` output (lists become tuples)."""
    if not isinstance(data, dict):
        raise CheckpointError("checkpoint config is not a dict")
    names = {f.name for f in dataclasses.fields(RiskWorldConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise CheckpointError(f"checkpoint config has unknown field '{unknown[0]}'")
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


REQUIRED = ("model", "config", "cache")


def read_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict, loaded with ``weights_only=True``.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: naming the file when torch cannot load it as a weights-only checkpoint
            (truncated, not a torch file, pickled objects) or it lacks the `REQUIRED` keys.
    """
    ckpt = load_weights_only(path, "RiskWorld checkpoint", device)
    missing = [k for k in REQUIRED if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: not a RiskWorld checkpoint (no '{missing[0]}' entry)")
    return ckpt


def load_model(
    path: str | os.PathLike, device: str | torch.device = "cpu", visual: str | None = None
) -> tuple[RiskWorld, dict[str, Any]]:
    """The model of a checkpoint (in eval mode, on ``device``) and the checkpoint dict.

    ``visual="precomputed"`` loads a camera checkpoint as a precomputed-feature model: the same
    weights without the camera encoder, reading the encoder's exported features
    (`riskworld_model.features`) instead of images.

    Raises:
        CheckpointError: naming the file when its config is invalid or its weights do not fit it.
    """
    ckpt = read_checkpoint(path, device)
    config = checkpoint_config(path, ckpt)
    weights = ckpt["model"]
    if visual == "precomputed" and config.visual == "camera":
        config = config.replace(visual="precomputed")
        weights = {k: v for k, v in weights.items() if not k.startswith("camera.")}
    model = RiskWorld(config)
    try:
        model.load_state_dict(weights)
    except (RuntimeError, KeyError, TypeError) as exc:
        first = str(exc).strip().splitlines()
        raise CheckpointError(
            f"{path}: the weights do not fit the model config stored with them "
            f"({first[1].strip() if len(first) > 1 else first[0] if first else exc})"
        ) from None
    return model.to(device).eval(), ckpt


def checkpoint_config(path: str | os.PathLike, ckpt: dict[str, Any]) -> RiskWorldConfig:
    """The `RiskWorldConfig` stored in a checkpoint dict.

    Raises:
        CheckpointError: naming the file when the stored config is not a valid config.
    """
    try:
        return config_from_dict(ckpt["config"])
    except (RiskprepError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: invalid model config ({exc})") from None


def cache_identity(cache: RiskCache) -> dict[str, Any]:
    """What a checkpoint records of the cache it trained on, and what evaluation compares."""
    m = cache.manifest
    return {
        "manifest_hash12": m["hash12"],
        "codebook": m["codebook"]["hash"],
        "content_version": cache.content_version,
        "extractor_version": cache.extractor_version,
    }
