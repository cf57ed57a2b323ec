"""The one weights-only file loader of the package: ``torch.load(..., weights_only=True)`` with
errors that name the file. Below both its users, `riskworld_model.checkpoint` (checkpoints) and
`riskworld_model.camera.backbone` (torchvision state dicts)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from riskprep.errors import CheckpointError


def load_weights_only(
    path: str | os.PathLike, what: str, device: str | torch.device = "cpu"
) -> Any:
    """``torch.load(path, weights_only=True)``: tensors and plain containers only, never pickled
    objects.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: naming the file and ``what`` it should be when torch cannot load it
            (truncated, another format, pickled objects).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file ({what})")
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # every failure of this call is about the file's content
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"{path}: not a readable {what} (truncated, another format, or pickled objects, "
            f"which are never loaded): {reason}"
        ) from None
