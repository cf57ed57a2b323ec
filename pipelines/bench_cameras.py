"""Benchmark: the camera path, on a synthetic town with cameras (2 cores), and on the real source.

Prints JSON lines: the render rate of `riskprep synth --cameras` (images/s, render + JPEG
encode) and its synth time; the cache's bytes per sample without and with stored images
(``cameras.store_images``) and its camera table's; loader samples/s at 6 x 256 x 704 with 2
DataLoader workers, batch 8, the network inputs plus the six images, from the dataroot's
JPEGs and from the cache's stored ones, against the same dataset without images in the
same run (after the first batch: worker start-up excluded; target >= 100 samples/s)::

    python pipelines/bench_cameras.py [--scenes 4] [--workdir DIR] [--source both]

Every line names its source (``"source": "synthetic"`` / ``"real"``, `bench_common`). The
synthetic town's cameras are rendered at 800 x 450. On the real source (``--dataroot``, default
the reference v1.0-mini dataroot) ``camera_render`` is always a ``"skipped"`` line (its images are
recorded, not rendered), and ``camera_cache`` / ``camera_loader`` run on the dataroot's own
images when its tables name camera keyframes whose files are all there; otherwise (the reference:
metadata and vector maps only) they too are ``"skipped"`` lines that say why. Canonical logs are
extracted before the builds, untimed: ``build_s`` is the cache build alone.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bench_common import (
    DEFAULT_SPEC,
    Town,
    add_source_options,
    add_workdir_option,
    chosen_sources,
    emit,
    extract_logs,
    real_data,
    time_loader,
    work_folder,
)

INPUTS = ("risk_hist", "map_layers", "actors", "actors_mask", "ego_hist", "command", "candidates")
BENCHES = ("camera_render", "camera_cache", "camera_loader")
"""The lines of each source."""


def _cache_and_loader(work: Path, data) -> None:
    """``camera_cache`` and ``camera_loader`` of ``data`` (a `Town` or `RealData` with its logs
    extracted): caches with camera records only and with stored images, built into ``work``."""
    from riskprep.build import BuildRequest, build_cache
    from riskworld_model.data import RiskCacheDataset

    work.mkdir(parents=True, exist_ok=True)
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
                dataroot=data.dataroot,
                version=data.version,
                out=str(work / "out"),
                logs=data.logs,
                progress=False,
            )
        )
    plain, stored = caches["records"], caches["stored"]
    table = Path(plain.cache) / "cameras.parquet"
    emit(
        {
            "bench": "camera_cache",
            **data.fields,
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
            plain.cache, fields=INPUTS, camera_root=data.dataroot, camera_size=(704, 256)
        ),
        "stored": RiskCacheDataset(
            stored.cache, fields=INPUTS, stored_images=True, camera_size=(704, 256)
        ),
    }
    rates = {k: time_loader(ds, 2, 8)["samples_per_s_after_first"] for k, ds in loaders.items()}
    emit(
        {
            "bench": "camera_loader",
            **data.fields,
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


def _synthetic(work: Path, scenes: int) -> None:
    from riskprep.synthetic import SynthConfig, write_dataroot

    config = SynthConfig(scenes=scenes, cameras=True)
    t0 = time.perf_counter()
    summary = write_dataroot(work / "synth", config)
    synth_s = time.perf_counter() - t0
    town = Town(work / "synth", config.version, work / "logs", synth_s, summary)
    cams = summary["cameras"]
    images = sorted((work / "synth").glob("samples/CAM_*/*.jpg"))
    samples = summary["counts"]["sample"]
    emit(
        {
            "bench": "camera_render",
            **town.fields,
            "size": cams["size"],
            "images": cams["images"],
            "images_per_s": cams["images_per_s"],
            "synth_s": round(synth_s, 2),
            "render_s": cams["render_seconds"],
            "image_bytes_per_sample": round(sum(f.stat().st_size for f in images) / samples),
        }
    )
    extract_logs(town)
    _cache_and_loader(work, town)


def missing_images(logs, dataroot: Path) -> str | None:
    """Why the camera benchmarks cannot run on ``logs`` of ``dataroot``, or None when they can:
    no camera keyframes in its tables, or files they name that are not there."""
    files = logs.cameras.column("filename").to_pylist()
    if not files:
        return (
            f"no camera images: the tables of {dataroot.name} name no camera keyframes "
            f"(0 camera images in its {len(logs.sample_tokens)} samples)"
        )
    absent = sum(not (dataroot / f).is_file() for f in files)
    if absent:
        return f"camera images missing: {absent} of the {len(files)} files its tables name"
    return None


def _real(work: Path, args: argparse.Namespace) -> None:
    from riskprep.sources import open_logs

    data = real_data(work, args.dataroot, args.version)
    emit(
        {
            "bench": "camera_render",
            **data.fields,
            "skipped": "renders the synthetic town's cameras; a real dataroot's images are "
            "recorded, not rendered",
        }
    )
    extract_logs(data, reuse=True)
    reason = missing_images(open_logs(data.logs), data.dataroot)
    if reason is not None:
        for bench in BENCHES[1:]:
            emit({"bench": bench, **data.fields, "skipped": reason})
        return
    _cache_and_loader(work / "real", data)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--scenes", type=int, default=4, help="scenes of the town (default 4)")
    add_workdir_option(
        p,
        "folder of the synthetic town (written afresh), its caches, and the real source's "
        "canonical logs (reused when they are that dataroot's) (default: a temporary folder)",
    )
    add_source_options(p)
    args = p.parse_args()
    names = chosen_sources(p, args)

    with work_folder(args.workdir) as work:
        if "synthetic" in names:
            _synthetic(work, args.scenes)
        if "real" in names:
            _real(work, args)


if __name__ == "__main__":
    main()
