"""An evaluation report laid out: its tables as text and markdown, its PNG figures (paper Fig. 2).

`format_report` (the console of ``riskworld eval``) and `format_markdown` (report.md) lay out the
same tables of a `riskworld_model.evaluate.evaluate_checkpoint` report: Table I, the references,
Tables II and III, the PRI diagnostics, temporal order and scalability.

The figures are drawn with matplotlib (Agg). Every panel shows the planning frame of its sample (x
right, y forward, forward up; the Frames section of docs/cache.md) with the ego footprint at the
lidar origin:

* ``risk_<token>.png``: the current-frame DRF channels and map layers of one sample
  (`riskprep.render.render_channels`);
* ``plans.png``: per sample, the map (drivable area, light) and the GT occupancy at t = 0 (dark),
  the K candidates (grey), the selected one (blue solid), the CSR anchor (orange dashed) and the
  GT path (green dash-dot);
* ``evolution_<token>.png``: the predicted occupancy O_t, t = 1..T, on the world grid, one panel
  per step, with the GT occupancy at t outlined (red), the planned (selected) path and its
  waypoint at t.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from riskprep.metrics import HORIZONS, PROTOCOLS, format_privileged
from riskprep.render import axes_grid, draw_ego, render_channels
from riskprep.spec import CacheSpec
from riskworld_model.grid import Grid

SELECTED = dict(color="tab:blue", ls="-", lw=2.0, marker=".", ms=5, label="RiskWorld (selected)")
ANCHOR = dict(color="tab:orange", ls="--", lw=2.0, marker=".", ms=5, label="CSR (anchor)")
GROUND_TRUTH = dict(color="tab:green", ls="-.", lw=2.0, label="GT")
CANDIDATE = dict(color="0.55", ls="-", lw=0.8)


@dataclass(frozen=True)
class FigureSample:
    """What the figures show of one sample (planning frame, metres).

    Attributes:
        token: sample token.
        risk: (C, H, W) current-frame DRF channels in [0, 1] on the risk grid.
        layers: (M, H, W) binary map layers on the risk grid.
        occupancy: (T + 1, H, W) GT occupancy at t = 0..T on the risk grid.
        candidates: (K, T, 2) candidate waypoints x, y.
        selected: index of the selected candidate.
        anchor: index of the CSR anchor.
        gt: (T, 2) GT path; gt_mask: (T,) where the future keyframe exists.
        predicted: (T + 1, H_w, W_w) predicted occupancy O_0..O_T on the world grid.
    """

    token: str
    risk: np.ndarray
    layers: np.ndarray
    occupancy: np.ndarray
    candidates: np.ndarray
    selected: int
    anchor: int
    gt: np.ndarray
    gt_mask: np.ndarray
    predicted: np.ndarray


def _extent(g: Grid | CacheSpec) -> tuple[float, float, float, float]:
    grid = g.grid if isinstance(g, CacheSpec) else g
    return grid.x_min, grid.x_max, grid.y_min, grid.y_max


def _frame(ax, spec: CacheSpec) -> None:
    draw_ego(ax, spec, color="tab:blue")
    x0, x1, y0, y1 = _extent(spec)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x right (m)", fontsize=7)
    ax.set_ylabel("y forward (m)", fontsize=7)
    ax.tick_params(labelsize=6)


def _save(plt, fig, out: Path) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def plan_figure(samples: list[FigureSample], spec: CacheSpec, out: str | Path) -> Path:
    """Candidates, the selected one, the CSR anchor and GT over map and occupancy, one panel per
    sample."""
    plt, fig, axes = axes_grid(len(samples), cols=min(3, len(samples)), size=4.2)
    drivable = (
        spec.channels.map.index("drivable_area") if "drivable_area" in spec.channels.map else None
    )
    for ax, s in zip(axes, samples, strict=True):
        occupied = s.occupancy[0] > 0
        background = (
            0.25 * s.layers[drivable].astype(np.float32)
            if drivable is not None
            else np.zeros(occupied.shape)
        )
        background = np.maximum(background, 0.8 * occupied)
        ax.imshow(
            background,
            extent=_extent(spec),
            origin="upper",
            cmap="Greys",
            vmin=0.0,
            vmax=1.0,
            interpolation="nearest",
        )
        for cand in s.candidates:
            ax.plot(cand[:, 0], cand[:, 1], **CANDIDATE)
        gt = s.gt[s.gt_mask.astype(bool)]
        ax.plot(gt[:, 0], gt[:, 1], **GROUND_TRUTH)
        ax.plot(s.candidates[s.anchor, :, 0], s.candidates[s.anchor, :, 1], **ANCHOR)
        ax.plot(s.candidates[s.selected, :, 0], s.candidates[s.selected, :, 1], **SELECTED)
        _frame(ax, spec)
        ax.set_title(f"{s.token}\nselected {s.selected}, CSR {s.anchor}", fontsize=7)
    axes[0].legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    return _save(plt, fig, Path(out))


def evolution_figure(sample: FigureSample, world: Grid, spec: CacheSpec, out: str | Path) -> Path:
    """The predicted occupancy O_1..O_T on the world grid with the GT outlined and the planned path,
    one panel per step."""
    steps = sample.predicted.shape[0] - 1
    plt, fig, axes = axes_grid(steps, cols=min(3, steps), size=3.4)
    path = sample.candidates[sample.selected]
    mappable = None
    for t, ax in enumerate(axes, start=1):
        mappable = ax.imshow(
            sample.predicted[t],
            extent=_extent(world),
            origin="upper",
            cmap="viridis",
            vmin=0.0,
            vmax=1.0,
            interpolation="nearest",
        )
        if sample.occupancy[t].any():
            ax.contour(
                sample.occupancy[t].astype(np.float32),
                levels=[0.5],
                extent=_extent(spec),
                origin="upper",
                colors="tab:red",
                linewidths=1.0,
            )
        ax.plot(path[:, 0], path[:, 1], color="white", lw=1.5)
        ax.plot(path[t - 1, 0], path[t - 1, 1], marker="o", color="tab:red", ms=5)
        _frame(ax, spec)
        ax.set_title(f"O_{t} (t = {t * spec.time.keyframe_interval:.1f} s)", fontsize=9)
    fig.suptitle(
        f"predicted occupancy (GT outlined red), planned path: {sample.token}", fontsize=10
    )
    fig.tight_layout(rect=(0, 0, 0.92, 0.96))
    fig.colorbar(
        mappable, cax=fig.add_axes((0.93, 0.15, 0.015, 0.7)), label="occupancy probability"
    )
    return _save(plt, fig, Path(out))


def write_figures(
    samples: list[FigureSample], world: Grid, spec: CacheSpec, out_dir: str | Path
) -> list[Path]:
    """The risk channels and the occupancy evolution of the first sample, the plans of all of
    them."""
    out_dir = Path(out_dir)
    first = samples[0]
    return [
        render_channels(
            first.risk,
            first.layers,
            spec,
            out_dir / f"risk_{first.token}.png",
            title=f"current-frame risk channels and map layers: {first.token}",
        ),
        plan_figure(samples, spec, out_dir / "plans.png"),
        evolution_figure(first, world, spec, out_dir / f"evolution_{first.token}.png"),
    ]


# ------------------------------------------------------------------------------------- tables

COLUMNS = (*HORIZONS, "avg")
"""The metric columns of a row: the horizons of `riskprep.metrics.HORIZONS`, then their mean."""


def _f(value: float | None, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _metrics(row: dict[str, Any]) -> list[str]:
    return [_f(row["L2"][h]) for h in COLUMNS] + [_f(row["CR"][h]) for h in COLUMNS]


METRIC_HEADER = [f"L2 {h}" for h in COLUMNS] + [f"CR {h}" for h in COLUMNS]
ABLATION_MARKS = {
    "bcs": ("no", "no", "-"),
    "csr": ("yes", "no", "-"),
    "no_transport": ("yes", "yes", "no"),
    "full": ("yes", "yes", "yes"),
}
"""Table III: whether CSR, PRI and flow transport are on in each selection (bcs: the base scorer's
choice, by the anchor rule on its own scores)."""


def _tables(report: dict[str, Any]) -> list[tuple[str, list[str], list[list[str]], str]]:
    """(title, header, rows, note) of every table of a report."""
    m = report["main"]
    n = f"n = {m['n_samples']} ({m['denominator']}); L2 in m, CR in %"
    tables = [
        (
            "Table I: planning (main row)",
            ["variant", "risk features", "params (M)", "FPS"] + METRIC_HEADER,
            [
                [m["variant"], m["risk_features"], _f(m["params"] / 1e6, 3), _f(m["fps"], 1)]
                + _metrics(m)
            ],
            f"protocol {report['protocol']}: {PROTOCOLS[report['protocol']]}; {n}; "
            f"FPS at batch 1 over {m['fps_samples']} samples on {m['device']} ({m['device_name']})",
        ),
        (
            "Reference: the cache's candidate set",
            ["selection"] + METRIC_HEADER,
            [[name] + _metrics(r) for name, r in report["references"].items()],
            "oracle: the candidate with the lowest GT 3 s error; "
            "bcs: the BCS choice of the main pass",
        ),
    ]
    if "baselines" in report:
        tables.append(baseline_table(report["baselines"], m))
    if "risk_features" in report:
        tables.append(
            (
                "Table II: RiskExpert features at inference (variant full)",
                ["risk features", "L2 avg", "CR avg", "replaced"],
                [
                    [r["risk_features"], _f(r["L2"]["avg"]), _f(r["CR"]["avg"]), _f(r["replaced"])]
                    if "unavailable" not in r
                    else [r["risk_features"], "n/a", "n/a", "n/a"]
                    for r in report["risk_features"]
                ],
                "zero: RiskExpert's features R set to 0; shuffle: each sample gets R of a sample "
                "from another scene (seeded cross-scene permutation); the weights, candidates, "
                "command and ego context, and CSR's direct read of the current occupancy channel "
                "stay the sample's own; replaced: share of samples where PRI replaced the anchor"
                + "".join(
                    f"; {r['risk_features']}: {r['unavailable']}"
                    for r in report["risk_features"]
                    if "unavailable" in r
                ),
            )
        )
        rows = [("bcs", report["references"]["bcs"], None)] + [
            (r["variant"], r, r["replaced"]) for r in report["variants"]
        ]
        tables.append(
            (
                "Table III: does each stage help? BCS choice, CSR anchor, No-Transport, Full",
                ["selection", "CSR", "PRI", "FT"] + METRIC_HEADER + ["replaced"],
                [[name, *ABLATION_MARKS[name]] + _metrics(r) + [_f(rep)] for name, r, rep in rows],
                "one checkpoint, one sample set; replaced: share of samples where the selection "
                "is not the CSR anchor",
            )
        )
        tables += [pri_table(name, d) for name, d in report["pri"].items()]
        tables.append(forecast_table_rows(report["forecast"]))
    if "temporal_order" in report:
        t = report["temporal_order"]
        tables.append(
            (
                "Temporal order: 3 s incoming-cell AUPRC",
                ["history", "AUPRC"],
                [["chronological", _f(t["chronological"], 4)], ["shuffled", _f(t["shuffled"], 4)]],
                f"difference {_f(t['difference'], 4)}, paired bootstrap 95% CI "
                f"[{', '.join(_f(v, 4) for v in t['ci95'] or (None, None))}] ({t['draws']} draws); "
                f"{t['n_samples']} samples, "
                f"{t['n_cells']} incoming cells, {t['n_positive']} positive",
            )
        )
        s = report["scalability"]
        tables.append(
            (
                "Candidate-count scalability (batch 1)",
                ["K", "forward ms", "world ms"],
                [[str(r["K"]), _f(r["forward_ms"], 2), _f(r["world_ms"], 2)] for r in s["rows"]],
                f"K = {s['rows'][-1]['K']} / K = {s['rows'][0]['K']}: "
                f"forward x{_f(s['forward_ratio'])}, world x{_f(s['world_ratio'])}; "
                f"medians of {s['iters']} calls on {s['device']} ({s['device_name']})",
            )
        )
    return tables


def baseline_table(
    baselines: dict[str, dict[str, Any]], model: dict[str, Any] | None = None
) -> tuple[str, list[str], list[list[str]], str]:
    """Table I's context: the reference planners of ``riskprep baselines`` on the same split and
    protocol (and the model's main row above them)."""
    rows = [["RiskWorld (main row)"] + _metrics(model)] if model is not None else []
    rows += [
        [name] + (_metrics(r) if "L2" in r else ["n/a"] * len(METRIC_HEADER))
        for name, r in baselines.items()
    ]
    notes = [f"{name}: {r['unavailable']}" for name, r in baselines.items() if "unavailable" in r]
    return (
        "Reference planners on the same split (riskprep baselines)",
        ["planner"] + METRIC_HEADER,
        rows,
        "go_straight, constant_velocity, ctrv: kinematic, from the ego history; ego_mlp: an MLP "
        "on the ego history fitted on the train split; oracle_candidate: the candidate of lowest "
        "GT 3 s error (privileged)" + "".join(f"; {n}" for n in notes),
    )


def _dist(d: dict[str, float | None]) -> str:
    return (
        f"p10 {_f(d['p10'], 4)}, median {_f(d['p50'], 4)}, p90 {_f(d['p90'], 4)}, "
        f"max {_f(d['max'], 3)}, > 0 on {_f(d['positive'])}"
    )


def _funnel_cell(v: dict[str, int]) -> str:
    return (
        f"{v['n']} -> corrected {v['corrected']}, triggered {v['triggered']}, eligible "
        f"{v['eligible']}, replaced {v['replaced']} (safer {v['replaced_safer']})"
    )


def pri_rows(d: dict[str, Any]) -> list[list[str]]:
    """(quantity, value) rows of one pass's `riskworld_model.diagnostics.pri_diagnostics`."""
    rows = [
        ["trigger fires", _f(d["triggered"])],
        ["an alternative is eligible", _f(d["alternative"])],
        ["replaced (both)", _f(d["replaced"])],
        ["anchor correction b > 0 at some step", _f(d["anchor_corrected"])],
        [
            "anchor max_j (r^F - r^C), mean / max",
            f"{_f(d['anchor_increase_mean'], 4)} / "
            f"{_f(d['anchor_increase_max'], 4)} (eta {d['margin']})",
        ],
        ["anchor collides (GT labels)", _f(d["anchor_collides"])],
        ["trigger fires when the anchor collides", _f(d["triggered_when_colliding"])],
    ]
    rows += [
        [
            f"anchor rho^F / rho^C, {name} steps (n = {v['steps']})",
            f"{_f(v['future'])} / {_f(v['persistence'])}",
        ]
        for name, v in d["rho"].items()
    ]
    rows += [
        [f"{name} over labelled candidate steps", _dist(v)]
        for name, v in (
            ("contrast factor tanh(|dE| / sqrt d)", d["distributions"]["contrast"]),
            ("gain gamma", d["distributions"]["gain"]),
            ("correction b", d["distributions"]["correction"]),
        )
    ]
    rk = d["ranking"]
    rows += [
        [
            f"AUROC / AUPRC of {name} on GT collisions ({rk['colliding']} of {rk['steps']} steps)",
            f"{_f(rk[key]['auroc'], 4)} / {_f(rk[key]['auprc'], 4)}",
        ]
        for name, key in (("p^C", "p_csr"), ("p^F", "p_future"))
    ]
    rows += [
        [
            f"d rho = rho^F - rho^C over {name} labelled candidate steps",
            f"mean {_f(v['mean'], 4)}, median {_f(v['p50'], 4)}, p90 {_f(v['p90'], 4)}",
        ]
        for name, v in d["delta_rho"].items()
    ]
    ra = d["replaced_anchors"]
    value = (
        f"{ra['n']}: anchor collides {ra['anchor_collides']}, "
        f"replacement collides {ra['replacement_collides']}"
    )
    if "vad" in ra:
        v = ra["vad"]
        value += (
            f"; under vad ({v['scored']} scored): anchor {v['anchor_collides']}, replacement "
            f"{v['replacement_collides']}"
        )
    rows.append(["replaced anchors (GT labels)", value])
    rows += [
        [f"colliding anchors, {kind}", _funnel_cell(v)]
        for kind, v in d["colliding_anchors"].items()
    ]
    c = d["constraints"]
    rows.append(
        [
            f"triggered samples with an alternative meeting each constraint ({c['n_triggered']})",
            f"no riskier {c['no_riskier']}, strictly safer {c['strictly_safer']}, mean error "
            f"{c['mean_error']}, prefix errors {c['prefix_errors']}; risk rows {c['risk_rows']}, "
            f"error rows {c['error_rows']}, all {c['all']}",
        ]
    )
    return rows


PRI_NOTE = (
    "PRI raises the anchor's risk only where its forecast occupancy rho^F exceeds the persistence "
    "rho^C; colliding anchors by the kind of their first colliding step: incoming (the object "
    "arrives after t = 0: PRI's scope), persistent (it stood there at t = 0: CSR's scope), "
    "unresolved (no stored box meets the footprint); safer: the replacement has fewer colliding "
    "labelled steps"
)


def pri_table(name: str, d: dict[str, Any]) -> tuple[str, list[str], list[list[str]], str]:
    """The PRI diagnostics table of pass ``name``."""
    return (
        f"PRI diagnostics ({name} pass)",
        ["quantity", "value"],
        pri_rows(d),
        f"shares of {d['n_samples']} samples; {PRI_NOTE}",
    )


FORECAST_ROWS = ("model", "no_transport", "persistence", "constant_velocity")


def forecast_table_rows(f: dict[str, Any]) -> tuple[str, list[str], list[list[str]], str]:
    """The forecast table: IoU at 0.5 and AUPRC per horizon of each forecast."""
    labels = list(f["samples"])
    header = ["forecast"] + [f"{k} {h}" for h in labels for k in ("IoU", "AUPRC")]
    rows = [
        [name] + [_f(f[name][h][k], 3) for h in labels for k in ("iou", "auprc")]
        for name in FORECAST_ROWS
        if name in f
    ]
    counts = ", ".join(
        f"{h}: {f['samples'][h]} samples, {f['positive_cells'][h]} occupied cells" for h in labels
    )
    c = f["current"]
    return (
        "Occupancy forecast O_t against occ[t] (world grid)",
        header,
        rows,
        "model: the evolution module's O_t (full pass), no_transport: with F_t = 0; persistence: "
        "occ[0] repeated; constant_velocity: the current actors moved at their velocity; a world "
        f"cell is occupied where at least half of it is; {counts}; the current occupancy O_0 "
        f"(PRI's persistence reference) against occ[0]: IoU {_f(c['iou'])}, AUPRC "
        f"{_f(c['auprc'])}, BCE {_f(c['bce'], 4)}",
    )


def _identity_lines(report: dict[str, Any]) -> list[str]:
    c, k = report["cache"], report["checkpoint"]
    return [
        f"command: {report['command']} (seed {report['seed']})",
        f"cache: {c['path']} ({c['name']}-{c['hash12']}, codebook {c['codebook_hash'][:12]}), "
        f"split {c['split']} ({c['n_split_samples']} samples)",
        f"checkpoint: {k['path']} (stage {k['stage']}, step {k['step']}; steps done "
        f"{', '.join(f'{s} {n}' for s, n in k['done'].items()) or 'none'}; trained on "
        f"{', '.join(f'{a} {str(v)[:12]}' for a, v in k['trained_on'].items()) or 'unknown'})",
        format_privileged(c.get("privileged_inputs")),
        *(f"WARNING: {w}" for w in report.get("warnings", [])),
    ]


def format_report(report: dict[str, Any]) -> str:
    """Human-readable text tables of a report (like `riskprep.metrics.format_result`)."""
    blocks = ["\n".join(_identity_lines(report))]
    for title, header, rows, note in _tables(report):
        widths = [max(len(x) for x in col) for col in zip(header, *rows, strict=True)]
        lines = [title] + [
            "  ".join(x.rjust(w) for x, w in zip(r, widths, strict=True)) for r in [header, *rows]
        ]
        blocks.append("\n".join(lines + ([note] if note else [])))
    return "\n\n".join(blocks)


def format_markdown(report: dict[str, Any]) -> str:
    """report.md: the identity, markdown tables mirroring Tables I-III and the other experiments,
    figures."""
    parts = ["# RiskWorld evaluation", "\n".join(f"- {line}" for line in _identity_lines(report))]
    for title, header, rows, note in _tables(report):
        table = [f"| {' | '.join(header)} |", f"|{'|'.join('---' for _ in header)}|"]
        table += [f"| {' | '.join(r)} |" for r in rows]
        parts.append(f"## {title}\n\n" + "\n".join(table) + (f"\n\n{note}" if note else ""))
    if "figures" in report:
        parts.append(
            "## Figures\n\n" + "\n".join(f"![{name}]({name})" for name in report["figures"])
        )
    return "\n\n".join(parts) + "\n"


def compare_markdown(reports: dict[str, dict[str, Any]]) -> str:
    """Reports of several models on one split side by side (``riskworld compare``): per model
    and RiskExpert-feature switch (normal, zero, shuffle: Table II), L2 and CR per horizon and
    averaged, and the share PRI replaced, with each model's checkpoint named."""
    header = ["model", "RiskExpert features", *METRIC_HEADER, "replaced"]
    rows, named = [], []
    for name, report in reports.items():
        named.append(f"- {name}: {report['checkpoint']['path']} on {report['cache']['path']}")
        rows += [
            [name, r["risk_features"], *_metrics(r), _f(r["replaced"])]
            for r in report.get("risk_features", [])
            if "L2" in r
        ]
    table = [f"| {' | '.join(header)} |", f"|{'|'.join('---' for _ in header)}|"]
    table += [f"| {' | '.join(r)} |" for r in rows]
    return "# Models side by side\n\n" + "\n".join(named) + "\n\n" + "\n".join(table) + "\n"
