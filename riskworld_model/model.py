"""RiskWorld: the full network, wiring RiskExpert, fusion, BCS / CSR, evolution and PRI (paper
sec. III).

``RiskWorld(config)(inputs, variant, risk_features)`` takes a batch of dequantized cache arrays
(`riskprep.schema`, with a leading batch axis B, float on the device):

=============== ======================= ==================================================
key             shape                   content
=============== ======================= ==================================================
risk_hist       (B, T_h, C, H, W)       DRF channels in [0, 1], oldest frame first
map_layers      (B, M, H, W)            binary map layers
actors          (B, A, T_h, F)          actor states (ACTOR_FEATURES), any A >= 1
actors_mask     (B, A, T_h)             1 where annotated
ego_hist        (B, T_h, 6)             ego states (EGO_FEATURES)
command         (B,)                    long: 0 right, 1 left, 2 straight
candidates      (B, K, T, 3)            x, y (m), heading (rad, CCW from +x); any K >= 1
visual          (B, C_v, H_v, W_v)      only with ``visual = "precomputed"``
images          (B, 6, 3, H_i, W_i)     uint8, only with ``visual = "camera"`` (W_i x H_i =
                                        ``camera_size``), with ``cam_intrinsic`` (B, 6, 3, 3)
                                        and ``cam_to_plan`` (B, 6, 4, 4) (`riskworld_model.data`)
=============== ======================= ==================================================

and returns a dict of tensors (world grid ``H_w x W_w``: `RiskWorldConfig.world_grid`; J = 4 risk
components: the 1/2/3 s prefixes and the tail; n = 3 prefixes):

* selection: ``selected`` (B,) the chosen candidate, ``anchor`` (B,) k_C, ``bcs_choice`` (B,) the
  same rule applied to BCS (sigmoid(c^B), BCS errors), ``triggered`` (B,), ``eligible`` (B, K),
  ``objective`` (B, K) J_k on r^F;
* scores: ``bcs_logits`` c^B and ``csr_logits`` c^C (B, K, T); ``bcs_errors`` and ``pred_errors``
  l (B, K, n) in metres; ``p_csr`` p^C, ``p_future`` p^F, ``correction`` b, ``gain`` gamma,
  ``bridge_logits`` z, ``rho_future``, ``rho_persistence``, ``delta_rho`` (B, K, T);
  ``delta_evidence`` (B, K, T, d); ``risk_csr`` r^C and ``risk_future`` r^F (B, K, J);
* world: ``risk_features`` R on the world grid after the ``risk_features`` switch and ``world`` W0
  (B, world_width, H_w, W_w), ``coverage`` M (1, 1, H_w, W_w); the forecast ``occ`` O_0..O_T
  (B, T+1, H_w, W_w), ``occ0_logits`` (B, H_w, W_w), ``scene`` S_0..S_T (B, T+1, S, H_w, W_w),
  ``flow`` F_1..F_T (B, T, 2, H_w, W_w) backward displacement in metres, ``source_logits`` B_t and
  ``sink_logits`` D_t (B, T, H_w, W_w); ``risk_fut_logits`` (B, T, C_f, H, W) RiskExpert's
  reconstruction of ``risk_fut`` (computed from the unperturbed features).

Targets on the risk grid (``occ``, ``flow``, ``source``, ``sink``) meet the world-grid outputs
through `riskworld_model.grid.resample` (or pooling by ``feature_stride`` without visual features).

Switches: ``variant="csr"`` returns the anchor as the selection (everything else unchanged);
``"no_transport"`` forces F_t = 0 in the rollout; ``risk_features="zero"`` zeroes RiskExpert's
features R before fusion, ``"shuffle"`` replaces them by RiskExpert's features of other samples,
the ``donor`` inputs (row b of the donor batch gives sample b its features). Either way only R
changes: the visual input, the candidates, the command and ego context of BCS, CSR's direct read
of the current ``occupancy`` channel, and every weight stay the sample's own (paper Table II:
"keeping model weights, visual inputs, candidate trajectories, and the selector fixed").
"""

from __future__ import annotations

import math
import typing
from typing import Literal

import numpy as np
import torch
from torch import Tensor, nn

from riskworld_model.config import RiskWorldConfig
from riskworld_model.evidence import (
    EvidenceEncoder,
    FootprintQueries,
    sample_state,
    sample_steps,
)
from riskworld_model.evolution import CurrentState, OccupancyEvolution, clip_occupancy
from riskworld_model.fusion import RiskVisualFusion
from riskworld_model.intervention import (
    PersistenceReferencedIntervention,
    anchor_index,
    constrained_replacement,
    planning_risk_summary,
)
from riskworld_model.risk_expert import RiskExpert
from riskworld_model.scorer import BaseCandidateScorer, CurrentStateRescoring

Variant = Literal["full", "csr", "no_transport"]
"""An inference variant: Full (PRI with transport), CSR (the CSR anchor), No-Transport."""
VARIANTS: tuple[str, ...] = typing.get_args(Variant)
RiskFeatures = Literal["normal", "zero", "shuffle"]
"""RiskExpert features at inference: the sample's own, zeroed, or another scene's."""
RISK_FEATURES: tuple[str, ...] = typing.get_args(RiskFeatures)
OUTPUTS = ("reconstruction", "scores", "forecast", "selection")
"""How far `RiskWorld.forward` runs (``until``)."""
EXPERT_INPUTS = ("risk_hist", "map_layers", "actors", "actors_mask", "ego_hist")
"""The inputs RiskExpert reads (those of a ``donor`` batch)."""


class RiskWorld(nn.Module):
    """The RiskWorld network (see the module docstring for inputs, outputs and switches)."""

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        self.config = config
        self.risk_expert = RiskExpert(config)
        if config.visual == "camera":
            from riskworld_model.camera import CameraEncoder

            self.camera = CameraEncoder(
                config.camera_backbone,
                config.world_grid,
                config.visual_channels,
                depth_bins=config.camera_depth_bins,
            )
        self.fusion = RiskVisualFusion(config)
        self.current = CurrentState(config)
        self.evolution = OccupancyEvolution(config)
        self.bcs = BaseCandidateScorer(config)
        self.csr = CurrentStateRescoring(config)
        self.evidence = EvidenceEncoder(config)
        self.intervention = PersistenceReferencedIntervention(config)

    def set_trainable(self, prefixes: tuple[str, ...]) -> None:
        """Train only the parameters whose names start with one of ``prefixes`` (``("",)``: all);
        freeze the rest (the stages of `riskworld_model.stages`). The modules named by a prefix
        (and those below them) are put in train mode, every other one in eval mode, so that a
        frozen module's buffers (BatchNorm statistics of the camera backbone) do not move either.

        With only ``intervention.bridge.`` trainable (calibration), the contrasts dE, d rho carry
        no gradient, so none reaches the forecast, the evidence encoder or the scorers.
        """
        known = {name for name, _ in self.named_modules()} | {
            name for name, _ in self.named_parameters()
        }
        unknown = [p for p in prefixes if p and p.rstrip(".") not in known]
        if not prefixes or unknown:
            raise ValueError(
                f"{unknown[0] if unknown else 'no prefix'!r} names no module "
                "or parameter of the model"
            )
        for name, param in self.named_parameters():
            param.requires_grad_(name.startswith(tuple(prefixes)))
        for name, module in self.named_modules():
            module.training = f"{name}.".startswith(tuple(prefixes))

    def check_inputs(self, inputs: dict[str, Tensor], visual: bool = True) -> None:
        """Raise ValueError naming the first missing or mis-shaped input (the camera inputs only
        with ``visual``: RiskExpert's reconstruction reads none)."""
        cfg = self.config
        b = inputs["risk_hist"].shape[0] if "risk_hist" in inputs else None
        expected = {
            "risk_hist": (b, cfg.history, cfg.risk_channels, cfg.grid_height, cfg.grid_width),
            "map_layers": (b, cfg.map_channels, cfg.grid_height, cfg.grid_width),
            "actors": (b, None, cfg.history, None),
            "actors_mask": (b, None, cfg.history),
            "ego_hist": (b, cfg.history, None),
            "command": (b,),
            "candidates": (b, None, cfg.future, 3),
        }
        if cfg.visual == "camera" and visual:
            w, h = cfg.camera_size
            expected |= {
                "images": (b, None, 3, h, w),
                "cam_intrinsic": (b, None, 3, 3),
                "cam_to_plan": (b, None, 4, 4),
            }
        for key, shape in expected.items():
            if key not in inputs:
                raise ValueError(f"inputs[{key!r}] is missing")
            got = tuple(inputs[key].shape)
            if len(got) != len(shape) or any(
                s is not None and s != g for s, g in zip(shape, got, strict=True)
            ):
                raise ValueError(
                    f"inputs[{key!r}] has shape {got}, "
                    f"expected {tuple('*' if s is None else s for s in shape)}"
                )
        if inputs["actors"].shape[:3] != inputs["actors_mask"].shape:
            raise ValueError("inputs['actors'] and inputs['actors_mask'] disagree on (B, A, T_h)")

    def current_world(
        self,
        inputs: dict[str, Tensor],
        risk_features: str = "normal",
        donor: dict[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        """RiskExpert (with the ``risk_features`` switch), fusion and the current state (S_0, O_0).

        ``donor`` (the `EXPERT_INPUTS` of other samples, batch first) is needed by, and only by,
        ``risk_features="shuffle"``. Returns ``risk_features``, ``world``, ``coverage``,
        ``risk_fut_logits``, ``scene0`` S_0 and ``occ0_logits``.
        """
        if risk_features not in RISK_FEATURES:
            raise ValueError(f"risk_features must be one of {RISK_FEATURES}, got {risk_features!r}")
        if (donor is not None) != (risk_features == "shuffle"):
            raise ValueError("risk_features='shuffle' needs donor inputs, and only it takes them")
        risk, reconstruction = self.risk_expert(*(inputs[key] for key in EXPERT_INPUTS))
        if risk_features == "zero":
            risk = torch.zeros_like(risk)
        elif risk_features == "shuffle":
            risk = self.risk_expert(*(donor[key] for key in EXPERT_INPUTS))[0]
        visual = inputs.get("visual")
        if self.config.visual == "camera":
            visual = self.camera(inputs["images"], inputs["cam_intrinsic"], inputs["cam_to_plan"])
        world, risk_on_world, coverage = self.fusion(risk, visual)
        scene, occ0_logits = self.current(world)
        return {
            "risk_features": risk_on_world,
            "world": world,
            "coverage": coverage,
            "risk_fut_logits": reconstruction,
            "scene0": scene,
            "occ0_logits": occ0_logits,
        }

    def predict_world(
        self,
        inputs: dict[str, Tensor],
        variant: str = "full",
        risk_features: str = "normal",
        donor: dict[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        """The shared world prediction (RiskExpert + fusion + current state + evolution), once per
        sample, for all K (``donor`` as in `current_world`). Returns the world keys of the module
        docstring."""
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        out = self.current_world(inputs, risk_features, donor)
        scene = out.pop("scene0")
        forecast = self.evolution(
            out["world"], scene, out["occ0_logits"], zero_flow=variant == "no_transport"
        )
        return {**out, **forecast}

    def forward(
        self,
        inputs: dict[str, Tensor],
        variant: str = "full",
        risk_features: str = "normal",
        donor: dict[str, Tensor] | None = None,
        until: str = "selection",
    ) -> dict[str, Tensor]:
        """Score, forecast, correct and select (see the module docstring; ``donor`` as in
        `current_world`).

        ``until`` stops early for training stages that need less (`riskworld_model.stages`):
        ``"reconstruction"`` returns only ``risk_fut_logits``; ``"scores"`` the current world and
        the BCS / CSR scores (``bcs_logits``, ``bcs_errors``, ``csr_logits``, ``pred_errors``,
        ``occ0_logits``, no forecast); ``"forecast"`` the world keys of `predict_world` (no
        scores); ``"selection"`` everything.
        """
        cfg = self.config
        self.check_inputs(inputs, visual=until != "reconstruction")
        if until not in OUTPUTS:
            raise ValueError(f"until must be one of {OUTPUTS}, got {until!r}")
        if until == "reconstruction":
            return {"risk_fut_logits": self.risk_expert(*(inputs[key] for key in EXPERT_INPUTS))[1]}
        if until == "scores":
            out = self.current_world(inputs, risk_features, donor)
            scene0 = out.pop("scene0")
        else:
            out = self.predict_world(inputs, variant, risk_features, donor)
            if until == "forecast":
                return out
            scene0 = out["scene"][:, 0]
        candidates = inputs["candidates"].float()
        lattice = cfg.footprint.lattice(candidates, *cfg.footprint_lattice)
        hidden, bcs_logits, bcs_errors = self.bcs(
            out["world"], lattice, candidates, inputs["command"].long(), inputs["ego_hist"]
        )
        # current-state evidence E^C of the shared encoder: what CSR reads and PRI contrasts with.
        # O_0 clipped by Pi_eps like every O_t, so that d rho = rho^F - rho^C is 0, not up to eps,
        # where nothing is forecast to arrive.
        occ0 = clip_occupancy(torch.sigmoid(out["occ0_logits"]), cfg.occupancy_eps)
        state = torch.cat([occ0[:, None].to(scene0.dtype), scene0], 1)
        if not cfg.csr_state_gradient:
            state = state.detach()
        queries = FootprintQueries.of(cfg, candidates)
        condition = self.evidence.condition(candidates)
        persistence = sample_state(state, queries, cfg)
        evidence_c = self.evidence(persistence, queries.mask, condition)
        csr_logits, errors = self.csr(
            hidden,
            lattice,
            state[:, 0],
            inputs["risk_hist"][:, -1],
            evidence_c if cfg.evidence == "shared" else torch.zeros_like(evidence_c),
        )
        bcs_logits, bcs_errors, csr_logits, errors = (
            x.float() for x in (bcs_logits, bcs_errors, csr_logits, errors)
        )
        out.update(
            bcs_logits=bcs_logits, bcs_errors=bcs_errors, csr_logits=csr_logits, pred_errors=errors
        )
        if until == "scores":
            return out
        forecast = torch.cat(
            [out["occ"][:, 1:, None].to(out["scene"].dtype), out["scene"][:, 1:]], 2
        )
        future = sample_steps(forecast, queries, cfg)
        pri = self.intervention(
            self.evidence(future, queries.mask, condition),
            queries.rho(future),
            evidence_c,
            queries.rho(persistence),
            csr_logits,
        )
        p_csr = torch.sigmoid(csr_logits)
        risk_csr = planning_risk_summary(p_csr, cfg.prefix_steps)
        risk_future = planning_risk_summary(pri["p_future"], cfg.prefix_steps)
        anchor = anchor_index(risk_csr, errors, cfg)
        selection = constrained_replacement(
            risk_future, risk_csr, errors, pri["correction"], anchor, cfg
        )
        if variant == "csr":
            selection["selected"] = anchor
        bcs_choice = anchor_index(
            planning_risk_summary(torch.sigmoid(bcs_logits), cfg.prefix_steps), bcs_errors, cfg
        )
        out.update(pri)
        out.update(selection)
        out.update(
            anchor=anchor,
            bcs_choice=bcs_choice,
            p_csr=p_csr,
            risk_csr=risk_csr,
            risk_future=risk_future,
        )
        return out


def parameter_counts(model: RiskWorld) -> dict[str, int]:
    """Parameters per top-level module and ``total``."""
    counts = {
        name: sum(p.numel() for p in module.parameters()) for name, module in model.named_children()
    }
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts


def synthetic_inputs(
    config: RiskWorldConfig,
    batch: int = 1,
    candidates: int | None = None,
    actors: int = 16,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> dict[str, Tensor]:
    """Random inputs with the shapes and value ranges of a dequantized cache batch (tests,
    benchmarks).

    Risk fields are uniform in [0, 1] quantized to 1/255, map layers binary, actors scattered over
    the grid with random headings and speeds (the last quarter absent), the ego driving forward at a
    random speed, and K candidates fanning out from it at random speeds and lateral offsets.
    """
    cfg = config
    k = cfg.candidates if candidates is None else candidates
    gen = torch.Generator().manual_seed(seed)
    th, t, h, w = cfg.history, cfg.future, cfg.grid_height, cfg.grid_width
    dt = cfg.keyframe_interval

    def uniform(*shape: int, lo: float = 0.0, hi: float = 1.0) -> Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=gen)

    heading = uniform(batch, actors, 1, lo=-math.pi, hi=math.pi).expand(-1, -1, th)
    speed = uniform(batch, actors, 1, hi=10.0)
    ago = (torch.arange(th) - (th - 1)) * dt  # seconds relative to now, (T_h,)
    x0 = uniform(batch, actors, 1, lo=cfg.x_min, hi=cfg.x_max)
    y0 = uniform(batch, actors, 1, lo=cfg.y_min, hi=cfg.y_max)
    vx, vy = speed * torch.cos(heading), speed * torch.sin(heading)
    group = torch.nn.functional.one_hot(
        torch.randint(0, 3, (batch, actors), generator=gen), 3
    ).float()
    group = group[:, :, None].expand(-1, -1, th, -1)
    actor_states = torch.cat(
        [
            torch.stack(
                [
                    x0 + vx * ago,
                    y0 + vy * ago,
                    torch.cos(heading),
                    torch.sin(heading),
                    vx,
                    vy,
                    torch.full_like(vx, 4.5),
                    torch.full_like(vx, 1.9),
                ],
                dim=-1,
            ),
            group,
        ],
        dim=-1,
    )
    actors_mask = (torch.arange(actors) < max(1, 3 * actors // 4))[None, :, None].expand(
        batch, -1, th
    )

    ego_speed = uniform(batch, 1, hi=12.0)
    ego_y = ego_speed * ago
    zeros = torch.zeros_like(ego_y)
    ego_hist = torch.stack(
        [zeros, ego_y, zeros, torch.ones_like(ego_y), zeros, ego_speed.expand(-1, th)], dim=-1
    )

    steps = (torch.arange(1, t + 1) * dt)[None, None]  # (1, 1, T) seconds
    cand_speed = uniform(batch, k, 1, hi=14.0)
    lateral = uniform(batch, k, 1, lo=-4.0, hi=4.0)
    cx = lateral * (steps / steps[..., -1:]) ** 2
    cy = cand_speed * steps
    path = torch.stack([cx, cy], dim=-1)
    delta = torch.diff(torch.cat([torch.zeros_like(path[:, :, :1]), path], dim=2), dim=2)
    cand_heading = torch.atan2(delta[..., 1], delta[..., 0])

    inputs = {
        "risk_hist": torch.round(255 * uniform(batch, th, cfg.risk_channels, h, w)) / 255,
        "map_layers": (uniform(batch, cfg.map_channels, h, w) < 0.3).float(),
        "actors": actor_states,
        "actors_mask": actors_mask.to(torch.uint8),
        "ego_hist": ego_hist,
        "command": torch.randint(0, 3, (batch,), generator=gen),
        "candidates": torch.cat([path, cand_heading[..., None]], dim=-1),
    }
    if cfg.visual == "precomputed":
        inputs["visual"] = torch.randn(batch, cfg.visual_channels, *cfg.visual_shape, generator=gen)
    if cfg.visual == "camera":
        w, h = cfg.camera_size
        intrinsic, cam_to_plan = nuscenes_rig(cfg.camera_size)
        inputs["images"] = torch.randint(0, 256, (batch, 6, 3, h, w), generator=gen).to(torch.uint8)
        inputs["cam_intrinsic"] = intrinsic.expand(batch, -1, -1, -1)
        inputs["cam_to_plan"] = cam_to_plan.expand(batch, -1, -1, -1)
    return {key: value.to(device) for key, value in inputs.items()}


def nuscenes_rig(size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """The real nuScenes camera rig (`riskprep.synthetic.cameras.RIG`, `CAMERAS` order) for images
    loaded at ``size``: intrinsics (6, 3, 3) after the loader's resize and crop and camera ->
    planning transforms (6, 4, 4) with the nominal LIDAR_TOP calibration, float32."""
    from riskprep.cameras import CAMERAS, homogeneous
    from riskprep.geometry import quat_to_matrix
    from riskprep.images import adjust_intrinsic, fit_geometry
    from riskprep.synthetic.cameras import NATIVE_SIZE, RIG
    from riskprep.synthetic.tables import LIDAR_TRANSLATION, yaw_quaternion

    g = fit_geometry(NATIVE_SIZE, size)
    lidar = homogeneous(
        quat_to_matrix(np.array(yaw_quaternion(-math.pi / 2))), np.array(LIDAR_TRANSLATION)
    )
    ks, poses = [], []
    for channel in CAMERAS:
        t, q, (f, cx, cy) = RIG[channel]
        ks.append(adjust_intrinsic(np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]]), g))
        poses.append(np.linalg.inv(lidar) @ homogeneous(quat_to_matrix(np.array(q)), np.array(t)))
    return torch.tensor(np.stack(ks), dtype=torch.float32), torch.tensor(
        np.stack(poses), dtype=torch.float32
    )
