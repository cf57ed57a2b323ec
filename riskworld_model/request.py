"""An evaluation request (`riskworld_model.evaluate`): what to evaluate, how, and its command line.

Below the evaluation driver and the passes, which both read it.
"""

from __future__ import annotations

from dataclasses import dataclass

from riskprep.choices import check_choices
from riskprep.errors import InputError
from riskprep.metrics import Protocol
from riskworld_model.model import RiskFeatures, Variant
from riskworld_model.visual import VisualSource


@dataclass(frozen=True)
class EvalRequest:
    """One evaluation.

    Attributes:
        cache: risk cache folder holding the split.
        ckpt: checkpoint path (`riskworld_model.checkpoint`).
        split: split to evaluate.
        variant: inference variant of the main row (`VARIANTS`).
        risk_features: RiskExpert features of the main row (`RISK_FEATURES`).
        protocol: planning-metric protocol (`riskprep.metrics.PROTOCOLS`).
        ablations: also Tables II and III and the PRI diagnostics.
        experiments: with ``ablations``, also the temporal-order experiment and the candidate-count
            scalability.
        batch: inference batch size.
        device: torch device string.
        out: folder for report.json, report.md and the figures, or None.
        seed: seed of the history derangements, the cross-scene feature shuffle and the bootstrap.
        write_preds: folder for one predictions parquet per scored selection, or None.
        visual, camera_root, stored_images: the visual input (`riskworld_model.visual.
            VisualSource`): ``none`` for a risk-only checkpoint, ``camera`` for a camera
            checkpoint (images from ``camera_root`` or the cache), ``precomputed:PATH`` for a
            precomputed one, or for a camera checkpoint fed exported features instead (its
            camera encoder is then not used).
    """

    cache: str
    ckpt: str
    split: str = "val"
    variant: Variant = "full"
    risk_features: RiskFeatures = "normal"
    protocol: Protocol = "vad"
    ablations: bool = True
    experiments: bool = True
    batch: int = 8
    device: str = "cpu"
    out: str | None = None
    seed: int = 0
    write_preds: str | None = None
    visual: str = "none"
    camera_root: str | None = None
    stored_images: bool = False

    def __post_init__(self) -> None:
        check_choices(self)
        if self.batch < 1:
            raise InputError(f"batch must be >= 1, got {self.batch}")
        VisualSource.parse(self.visual, self.camera_root, self.stored_images)  # fails early

    @property
    def visual_source(self) -> VisualSource:
        return VisualSource.parse(self.visual, self.camera_root, self.stored_images)


def command_line(req: EvalRequest) -> str:
    """The ``riskworld eval`` command of a request (recorded in its report)."""
    parts = [
        "riskworld eval",
        f"--cache {req.cache}",
        f"--ckpt {req.ckpt}",
        f"--split {req.split}",
        f"--variant {req.variant}",
        f"--risk-features {req.risk_features}",
        f"--protocol {req.protocol}",
        f"--batch {req.batch}",
        f"--device {req.device}",
        f"--seed {req.seed}",
    ]
    if not req.ablations:
        parts.append("--no-ablations")
    elif not req.experiments:
        parts.append("--no-experiments")
    if req.out:
        parts.append(f"--out {req.out}")
    if req.write_preds:
        parts.append(f"--write-preds {req.write_preds}")
    return " ".join(parts)
