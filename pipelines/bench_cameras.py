"""Benchmark: the camera path, on a synthetic town with cameras (2 cores).

Prints JSON lines: the render rate of `riskprep synth --cameras` (images/s, render + JPEG
encode) and its synth time; the bytes of the images and of the cache's camera table per sample;
loader samples/s of `RiskCacheDataset(..., camera_root=..., camera_size=(704, 256))` with 2
DataLoader workers, batch 8, the network inputs plus the six images, against the same dataset
without images in the same run (target: >= 100 samples/s with images)::

    python pipelines/bench_cameras.py [--scenes 2] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bench_common import DEFAULT_SPEC, add_workdir_option, emit, work_folder

INPUTS = ("risk_hist", "map_layers", "actors", "actors_mask", "ego_hist", "command", "candidates")


def _samples_per_s(dataset, workers: int = 2, batch: int = 8) -> float:
    import torch

    from riskworld_model.data import collate

    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch, num_workers=workers, collate_fn=collate
    )
    t0, n = time.perf_counter(), 0
    for b in loader:
        n += len(b)
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=2, help="scenes of the town (default 2)")
    add_workdir_option(p)
    args = p.parse_args()

    from riskprep.build import BuildRequest, build_cache
    from riskprep.synthetic import SynthConfig, write_dataroot
    from riskworld_model.data import RiskCacheDataset

    with work_folder(args.workdir) as work:
        config = SynthConfig(scenes=args.scenes, cameras=True)
        t0 = time.perf_counter()
        summary = write_dataroot(work / "synth", config)
        synth_s = time.perf_counter() - t0
        cams = summary["cameras"]
        images = sorted((work / "synth").glob("samples/CAM_*/*.jpg"))
        samples = summary["counts"]["sample"]
        emit(
            {
                "bench": "camera_render",
                "size": cams["size"],
                "images": cams["images"],
                "images_per_s": cams["images_per_s"],
                "synth_s": round(synth_s, 2),
                "render_s": cams["render_seconds"],
                "image_bytes_per_sample": round(sum(f.stat().st_size for f in images) / samples),
            }
        )
        built = build_cache(
            BuildRequest(
                spec_path=DEFAULT_SPEC,
                dataroot=work / "synth",
                version=config.version,
                out=str(work / "out"),
                progress=False,
            )
        )
        table = Path(built.cache) / "cameras.parquet"
        plain = RiskCacheDataset(built.cache, fields=INPUTS)
        with_images = RiskCacheDataset(
            built.cache, fields=INPUTS, camera_root=work / "synth", camera_size=(704, 256)
        )
        base, cam = _samples_per_s(plain), _samples_per_s(with_images)
        emit(
            {
                "bench": "camera_loader",
                "camera_size": [704, 256],
                "workers": 2,
                "batch": 8,
                "samples": len(plain),
                "samples_per_s": round(cam, 1),
                "without_images_samples_per_s": round(base, 1),
                "cache_bytes_per_sample": round(built.bytes / built.samples),
                "camera_table_bytes_per_sample": round(table.stat().st_size / built.samples, 1),
                "target_samples_per_s": 100,
            }
        )


if __name__ == "__main__":
    main()
