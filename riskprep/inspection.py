"""`riskprep inspect`: what a cache holds, from its manifest, index and shard files."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from riskprep.metrics import format_privileged
from riskprep.schema import COMMANDS
from riskprep.store.layout import join
from riskprep.store.reader import RiskCache


def inspect_cache(path: str) -> dict[str, Any]:
    """Counts, channels, array dtypes and stored bytes per sample, per-split and per-command
    stats, skips."""
    cache = RiskCache(path)
    m, c, n = cache.manifest, cache.columns, len(cache)
    per_array: dict[str, int] = {}
    for shard in m["shards"].values():
        for rel in shard["files"]:
            name = rel.split("/")[1]
            per_array[name] = per_array.get(name, 0) + cache.fs.size(join(cache.root, rel))
    splits = {}
    for split in sorted(set(c["split"])):
        sel = c["split"] == split
        commands = Counter(int(v) for v in c["command"][sel])
        splits[split] = {
            "samples": int(sel.sum()),
            "full_future": int(c["has_full_future"][sel].sum()),
            "scenes": int(len(set(c["scene"][sel]))),
            "commands": {COMMANDS[k]: int(commands.get(k, 0)) for k in range(len(COMMANDS))},
            "ego_speed_mean": float(np.mean(c["ego_speed"][sel])),
            "actors_mean": float(np.mean(c["n_actors"][sel])),
        }
    return {
        "cache": cache.url,
        "name": m["name"],
        "hash12": m["hash12"],
        "schema_version": m["schema_version"],
        "content_version": cache.content_version,
        "extractor_version": cache.extractor_version,
        "stale": cache.stale,
        "samples": n,
        "shards": m["counts"]["shards"],
        "shard_size": cache.spec.store.shard_size,
        "channels": m["channels"],
        "arrays": {
            k: {
                "shape": v["shape"],
                "dtype": v["dtype"],
                "scale": v["scale"],
                "bytes_per_sample": round(per_array.get(k, 0) / max(n, 1), 1),
            }
            for k, v in m["arrays"].items()
        },
        "bytes_per_sample": round(sum(per_array.values()) / max(n, 1), 1),
        "splits": splits,
        "codebook": m["codebook"],
        "cameras": m["cameras"],
        "privileged_inputs": m.get("privileged_inputs"),
        "source": m["source"],
        "boxes_dropped": m["counts"].get("boxes_dropped", 0),
        "skip_counts": m["skip_counts"],
    }


def _cameras_line(c: dict[str, Any]) -> str:
    if not c["images"]:
        return "cameras: none (the dataroot has no CAM_* sample_data)"
    return (
        f"cameras: {c['images']} images, {c['samples_with_all']} samples with all "
        f"{len(c['channels'])}; images stored in the cache: {'yes' if c['stored_images'] else 'no'}"
    )


def _source_text(source: dict[str, Any]) -> str:
    """The logs a cache was built from: adapter (caches older than the ``name`` field are
    nuScenes), dataroot, version and, for nuScenes, the devkit that read it."""
    devkit = source.get("devkit_version")
    return f"{source.get('name', 'nuscenes')} {source['dataroot']} {source['version']}" + (
        f" (devkit {devkit})" if devkit else ""
    )


def format_report(r: dict[str, Any]) -> str:
    """Human-readable form of `inspect_cache`."""
    lines = [
        f"{r['cache']}  ({r['name']}-{r['hash12']}, schema {r['schema_version']}, content version "
        f"{r['content_version']}, extractor version {r['extractor_version']}"
        f"{'; STALE: this riskprep builds other bytes, rebuild it' if r['stale'] else ''})",
        f"samples {r['samples']} in {r['shards']} shards of {r['shard_size']}; "
        f"{r['bytes_per_sample'] / 1024:.1f} KiB per sample stored",
        f"source {_source_text(r['source'])}; "
        f"codebook {r['codebook']['hash'][:12]} ({r['codebook']['n_train']} train futures)",
        _cameras_line(r["cameras"]),
        format_privileged(r["privileged_inputs"]),
        "risk channels: " + ", ".join(r["channels"]["risk"]),
        "map layers:    " + ", ".join(r["channels"]["map"]),
        "future risk:   " + ", ".join(r["channels"]["risk_future"]),
        f"{'array':16s} {'shape':22s} {'dtype':8s} {'KiB/sample':>10s}",
    ]
    for name, a in r["arrays"].items():
        lines.append(
            f"{name:16s} {str(tuple(a['shape'])):22s} {a['dtype']:8s} "
            f"{a['bytes_per_sample'] / 1024:10.2f}"
        )
    for split, s in r["splits"].items():
        cmd = ", ".join(f"{k} {v}" for k, v in s["commands"].items())
        lines.append(
            f"split {split}: {s['samples']} samples ({s['full_future']} with a full future) in "
            f"{s['scenes']} scenes; commands: {cmd}; mean ego speed {s['ego_speed_mean']:.1f} m/s, "
            f"mean actors {s['actors_mean']:.1f}"
        )
    skips = ", ".join(f"{k}={v}" for k, v in r["skip_counts"].items()) or "none"
    lines.append(
        f"skipped in extraction: {skips}; "
        f"object boxes beyond actors.max_boxes: {r['boxes_dropped']}"
    )
    return "\n".join(lines)
