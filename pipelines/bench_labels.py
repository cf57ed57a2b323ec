"""Benchmark: planning labels and world-model targets per sample, one core, default spec.

On each data source of ``--source`` (default both): the synthetic town at nuScenes density and
the real nuScenes dataroot of ``--dataroot`` (default
the reference v1.0-mini dataroot beside the checkout, `bench_common.REAL_DATAROOT`); the codebook
is fitted on the source's own logs, ``--samples`` samples evenly spread over them are timed.
Prints JSON lines per source, each naming it (``"source": "synthetic"`` / ``"real"``):
``labels`` (everything `Labeller.label` computes: ego history / future / command, candidates,
collision labels, prefix errors, actors, object boxes, occupancy / flow / source / sink) without
the future risk fields, and ``labels_with_risk_fut`` including the ``risk_fut`` rasterization of
the T future frames. Target: <= 3 ms per sample.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from bench_common import (
    DEFAULT_SPEC,
    add_source_options,
    add_town_options,
    add_workdir_option,
    chosen_sources,
    data_sources,
    emit,
    work_folder,
)


def _time(pipeline, rows, contexts) -> float:
    pipeline.label(contexts[rows[0]])  # JIT warm-up
    t0 = time.perf_counter()
    for r in rows:
        pipeline.label(contexts[r])
    return (time.perf_counter() - t0) / len(rows)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_town_options(p, 6)
    p.add_argument("--samples", type=int, default=120, help="samples timed per source")
    p.add_argument("--spec", type=Path, default=DEFAULT_SPEC)
    add_workdir_option(p)
    add_source_options(p)
    args = p.parse_args()
    names = chosen_sources(p, args)
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from riskprep.codebook import fit_codebook
    from riskprep.sample import SamplePipeline
    from riskprep.sources import open_logs
    from riskprep.spec import load_spec

    spec = load_spec(args.spec)
    with work_folder(args.workdir) as work:
        for _, data in data_sources(args, names, work):
            logs = open_logs(data.logs)
            codebook = fit_codebook(logs, spec)
            rows = np.linspace(0, len(logs.sample_tokens) - 1, args.samples).astype(int).tolist()
            full = SamplePipeline(logs, spec, codebook)
            contexts = {r: full.context(r) for r in rows}
            without = replace(spec, channels=replace(spec.channels, risk_future=()))
            t_plain = _time(SamplePipeline(logs, without, codebook), rows, contexts)
            t_full = _time(full, rows, contexts)
            base = {
                "samples": len(rows),
                "target_ms": 3.0,
                "grid": [spec.grid.height, spec.grid.width],
                "candidates": spec.candidates.count,
            }
            emit(
                {
                    "bench": "labels",
                    **data.fields,
                    "ms_per_sample": round(t_plain * 1e3, 3),
                    **base,
                }
            )
            emit(
                {
                    "bench": "labels_with_risk_fut",
                    **data.fields,
                    "ms_per_sample": round(t_full * 1e3, 3),
                    "risk_future_channels": list(spec.channels.risk_future),
                    **base,
                }
            )


if __name__ == "__main__":
    main()
