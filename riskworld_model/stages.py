"""The training stages (paper sec. III-E) as one table: what each trains, on which loss, from
which arrays.

The paper: "The training of RiskWorld starts from pretraining RiskExpert through future risk-field
reconstruction. Training then proceeds to risk-visual fusion and current-world scoring, followed
by occupancy evolution. [...] During final calibration, the representation, evolution module,
evidence encoders, and current-world scorer are frozen. [...] only the incoming-risk bridge is
optimized."

=============  ====================================  ==========================================
stage          trains (parameter-name prefixes)      loss (`riskworld_model.losses`)
=============  ====================================  ==========================================
expert         ``risk_expert.``                      future risk-field reconstruction
scorer         ``fusion.``, ``bcs.``, ``csr.``,      BCS / CSR collision BCE and prefix-error
               ``current.``, ``evidence.`` (shared   smooth-L1, O_0 BCE on ``occ[0]``
               evidence), and ``camera.``
evolution      ``evolution.``                        O_t BCE, masked flow, source/sink BCE
calibration    ``intervention.bridge.``              L_cal, event-balanced batches (held-out
                                                     scenes with ``holdout_every``), AdamW at
                                                     the paper's 1e-4 (``calibration_lr``)
=============  ====================================  ==========================================

Every module a stage does not train runs in eval mode during that stage (`RiskWorld.
set_trainable`): the BatchNorm statistics of a frozen camera backbone stay those BCS, CSR and O_0
were fitted on.

**Where the current state trains (our reading).** CSR rescores with current-state evidence, the
predicted current occupancy O_0 = sigma(f_O(S_0)), S_0 = f_scene(W0) (`evolution.CurrentState`,
the model's ``current`` module). The paper places f_scene and f_O in the evolution section, but if
they trained in the evolution stage, CSR (frozen after the scorer stage) would have been fitted on
the O_0 of random weights and would then read a different O_0. So the current state trains with
current-world scoring, supervised by ``occ[0]``, and is frozen afterwards: nothing CSR reads changes
after the scorer stage (tested). The evolution stage starts from that fixed (S_0, O_0) and learns
the motion context f_C, the flow, the ConvGRU and the source/sink heads; the persistence reference
of PRI, which repeats (O_0, S_0), is fixed too.

**The camera encoder** (``visual = "camera"``) trains with fusion and current-world scoring, the
stage where the paper's visual features first meet the risk representation, and is frozen
afterwards like fusion: the evolution stage and calibration read fixed visual features.

**The evidence encoder (our reading, issue 25).** The paper names no loss of its own for it, says
CSR "updates this evaluation using current-state evidence" and freezes "evidence encoders" in
calibration. It is CSR's encoder of current-state evidence (`riskworld_model.evidence`): E^C of
(O_0, S_0) enters CSR, so CSR's losses train it in the scorer stage, and PRI reuses the frozen
encoder for E^F and E^C. The ablation ``evidence = "random"`` keeps its seeded initialization and
CSR reads none of it (the reading before issue 25); the scorer stage then leaves ``evidence.``
frozen. ``pri_bce=True`` (``riskworld train --pri-bce``) swaps in `PRI_BCE_EVOLUTION`: the
evolution stage also trains the bridge with a BCE of p^F on the collision labels, a term the paper
does not list (the encoder stays frozen: CSR reads it).

**Gradients into the trunk.** CSR reads the BCS step embedding detached, and by default
(`RiskWorldConfig.csr_state_gradient` False) the current state (O_0, S_0) too: CSR's losses train
CSR and the evidence encoder only, the BCS row stays the base scorer's, and O_0 is fitted to
``occ[0]`` alone (the persistence reference PRI compares with is not bent toward collision
labels). The default was chosen by measurement on a development town, never on val (docs/model.md,
"The method's effect").

**Calibration data (our choice; the paper does not say).** The bridge corrects CSR's collision
logits, so it can only learn from CSR's errors. On the scenes CSR was fitted on those errors are
much smaller than on new scenes (on a small train split CSR nearly memorizes its labels), and a
bridge calibrated there learns to stay silent. ``holdout_every = k`` keeps every k-th train scene
out of the stages that fit the network and calibrates the bridge on those scenes only (stages with
``heldout``); the default 0 trains every stage on the whole train split.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from riskworld_model.losses import (
    calibration_loss,
    evolution_loss,
    evolution_pri_loss,
    expert_loss,
    scorer_loss,
)

INPUTS = ("risk_hist", "map_layers", "actors", "actors_mask", "ego_hist", "command", "candidates")
"""Cache arrays the network reads (`riskworld_model.model`)."""


@dataclass(frozen=True)
class Stage:
    """One training stage.

    Attributes:
        name: the stage's name (``riskworld train --stage``).
        trains: prefixes of the names of the parameters that train; every other one is frozen.
        loss: ``(forward output, batch, config) -> (total, logged components)``.
        reads: cache arrays the loss reads besides `INPUTS`.
        until: how far the forward runs (`riskworld_model.model.OUTPUTS`): no further than the loss
            needs.
        balanced: draw event-balanced batches (samples with a collision label make half of each).
        heldout: with ``holdout_every`` (`riskworld_model.train.TrainConfig`), train on the held-out
            scenes of the train split only; the other stages then never see them.
        optional: prefixes that train too when the model has that module (the camera encoder
            ``camera.`` of ``visual = "camera"``).
        evidence: also trains the shared evidence encoder ``evidence.`` when the model's
            ``evidence`` is ``shared`` (frozen at its initialization with ``random``).
        lr: the `riskworld_model.train.TrainConfig` field holding the stage's AdamW learning
            rate: ``lr``, or ``calibration_lr`` (the paper's 1e-4 for the bridge).
    """

    name: str
    trains: tuple[str, ...]
    loss: Callable
    reads: tuple[str, ...]
    until: str = "selection"
    balanced: bool = False
    heldout: bool = False
    optional: tuple[str, ...] = ()
    evidence: bool = False
    lr: str = "lr"

    def prefixes(self, model) -> tuple[str, ...]:
        """`trains` plus the `optional` prefixes of the modules ``model`` has, plus ``evidence.``
        where `evidence` applies."""
        children = dict(model.named_children())
        shared = self.evidence and model.config.evidence == "shared"
        return (
            self.trains
            + tuple(p for p in self.optional if p.rstrip(".") in children)
            + (("evidence.",) if shared else ())
        )


_SCORING = ("cand_coll", "cand_coll_mask", "cand_err", "ego_fut_mask")
_EVOLUTION = ("occ", "flow", "flow_mask", "source", "sink", "ego_fut_mask")

STAGES: dict[str, Stage] = {
    s.name: s
    for s in (
        Stage(
            "expert",
            ("risk_expert.",),
            expert_loss,
            ("risk_fut", "ego_fut_mask"),
            until="reconstruction",
        ),
        Stage(
            "scorer",
            ("fusion.", "bcs.", "csr.", "current."),
            scorer_loss,
            (*_SCORING, "occ"),
            until="scores",
            optional=("camera.",),
            evidence=True,
        ),
        Stage("evolution", ("evolution.",), evolution_loss, _EVOLUTION, until="forecast"),
        Stage(
            "calibration",
            ("intervention.bridge.",),
            calibration_loss,
            _SCORING,
            balanced=True,
            heldout=True,
            lr="calibration_lr",
        ),
    )
}
"""The stages in training order."""

PRI_BCE_EVOLUTION = Stage(
    "evolution",
    ("evolution.", "intervention."),
    evolution_pri_loss,
    (*_EVOLUTION, "cand_coll", "cand_coll_mask"),
)
"""The evolution stage of ``pri_bce=True``: also PRI's bridge, with the p^F BCE."""


def stage_table(pri_bce: bool = False) -> dict[str, Stage]:
    """`STAGES`, with `PRI_BCE_EVOLUTION` as the evolution stage when ``pri_bce``."""
    return {**STAGES, "evolution": PRI_BCE_EVOLUTION} if pri_bce else dict(STAGES)


EVAL_FIELDS = INPUTS + ("cand_err", "occ", "cand_coll", "cand_coll_mask", "ego_fut_mask")
"""Cache arrays an evaluation pass reads (`riskworld_model.evaluate`: the inputs, the oracle's
errors, the GT occupancy, the collision labels of the PRI diagnostics)."""
DIAGNOSTIC_FIELDS = ("fut_boxes", "fut_boxes_mask")
"""What an evaluation pass reads besides `EVAL_FIELDS`: the object boxes that tell an incoming
collision from a persistent one (`riskworld_model.inference`)."""

DEFAULT_FIELDS = tuple(
    dict.fromkeys(
        INPUTS
        + tuple(n for s in (*STAGES.values(), PRI_BCE_EVOLUTION) for n in s.reads)
        + EVAL_FIELDS
    )
)
"""The arrays `riskworld_model.data.RiskCacheDataset` reads by default: `INPUTS`, the `Stage.reads`
of every training stage (`PRI_BCE_EVOLUTION` included) and `EVAL_FIELDS`, so that training and
evaluation never miss an array. Of the stored arrays it leaves out only the evaluation-protocol GT
that no loss reads (``ego_fut``, ``fut_boxes``, ``fut_boxes_mask``, ``fut_boxes_class``)."""
