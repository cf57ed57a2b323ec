"""Benchmark: the camera path, on a synthetic town with cameras (2 cores).

Prints JSON lines: the render rate of `riskprep synth --cameras` (images/s, render + JPEG
encode) and its synth time; the cache's bytes per sample without and with stored images
(``cameras.store_images``) and its camera table's; loader samples/s at 6 x 256 x 704 with 2
DataLoader workers, batch 8, the network inputs plus the six images, from the dataroot's
800 x 450 JPEGs and from the cache's stored ones, against the same dataset without images in the
same run (after the first batch: worker start-up excluded; target >= 100 samples/s)::

    python pipelines/bench_cameras.py [--scenes 4] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bench_common import DEFAULT_SPEC, add_workdir_option, emit, time_loader, work_folder

INPUTS = ("risk_hist", "map_layers", "actors", "actors_mask", "ego_hist", "command", "candidates")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=4, help="scenes of the town (default 4)")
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
        spec = work / "stored.toml"
        spec.write_text(
            f'inherit = "{DEFAULT_SPEC}"\nname = "stored"\n'
            "[cameras]\nstore_images = true\nstored_size = [704, 256]\njpeg_quality = 90\n"
        )
        caches = {}
        for name, spec_path in (("records", DEFAULT_SPEC), ("stored", spec)):
            caches[name] = build_cache(
                BuildRequest(
                    spec_path=spec_path,
                    dataroot=work / "synth",
                    version=config.version,
                    out=str(work / "out"),
                    logs=work / "logs",
                    progress=False,
                )
            )
        plain, stored = caches["records"], caches["stored"]
        table = Path(plain.cache) / "cameras.parquet"
        emit(
            {
                "bench": "camera_cache",
                "samples": plain.samples,
                "bytes_per_sample": round(plain.bytes / plain.samples),
                "with_stored_images_bytes_per_sample": round(stored.bytes / stored.samples),
                "camera_table_bytes_per_sample": round(table.stat().st_size / plain.samples, 1),
                "build_s": round(plain.seconds, 2),
                "with_stored_images_build_s": round(stored.seconds, 2),
            }
        )
        loaders = {
            "none": RiskCacheDataset(plain.cache, fields=INPUTS),
            "dataroot": RiskCacheDataset(
                plain.cache, fields=INPUTS, camera_root=work / "synth", camera_size=(704, 256)
            ),
            "stored": RiskCacheDataset(
                stored.cache, fields=INPUTS, stored_images=True, camera_size=(704, 256)
            ),
        }
        rates = {k: time_loader(ds, 2, 8)["samples_per_s_after_first"] for k, ds in loaders.items()}
        emit(
            {
                "bench": "camera_loader",
                "camera_size": [704, 256],
                "workers": 2,
                "batch": 8,
                "samples": len(loaders["none"]),
                "dataroot_samples_per_s": rates["dataroot"],
                "stored_samples_per_s": rates["stored"],
                "without_images_samples_per_s": rates["none"],
                "target_samples_per_s": 100,
            }
        )


if __name__ == "__main__":
    main()
