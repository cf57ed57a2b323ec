"""Where an evaluation's numbers come from: the cache and checkpoint a report names, and the
warnings when the two do not belong together (`riskworld_model.evaluate`)."""

from __future__ import annotations

from typing import Any

from riskprep.store.reader import RiskCache
from riskprep.versions import CONTENT_VERSION, EXTRACTOR_VERSION
from riskworld_model.checkpoint import cache_identity
from riskworld_model.request import EvalRequest, command_line


def cache_warnings(cache: RiskCache, ckpt: dict[str, Any]) -> list[str]:
    """Why the numbers may not mean what they seem: a cache other than the one the checkpoint
    trained on, or one this riskprep would build differently (another content version)."""
    out = []
    trained, now = ckpt.get("cache", {}), cache_identity(cache)
    if trained != now:
        diff = ", ".join(
            f"{k} {trained.get(k)} -> {v}" for k, v in now.items() if trained.get(k) != v
        )
        out.append(f"{cache.url} is not the cache the checkpoint trained on ({diff})")
    if cache.stale:
        out.append(
            f"{cache.url} was built by content version {cache.content_version}, extractor version "
            f"{cache.extractor_version}; this riskprep builds {CONTENT_VERSION}, "
            f"{EXTRACTOR_VERSION}"
        )
    return out


def report_identity(
    req: EvalRequest, cache: RiskCache, ckpt: dict[str, Any], n: int
) -> dict[str, Any]:
    """What a report says it is of: its command and seed, the cache, the split, the checkpoint."""
    return {
        "command": command_line(req),
        "seed": req.seed,
        "cache": {
            "path": cache.url,
            "name": cache.manifest["name"],
            "hash12": cache.manifest["hash12"],
            "codebook_hash": cache.manifest["codebook"]["hash"],
            "content_version": cache.content_version,
            "split": req.split,
            "n_split_samples": n,
            "privileged_inputs": cache.manifest.get("privileged_inputs"),
        },
        "checkpoint": {
            "path": req.ckpt,
            "stage": ckpt.get("stage"),
            "step": ckpt.get("step"),
            "done": dict(ckpt.get("done", {})),
            "trained_on": dict(ckpt.get("cache", {})),
        },
    }
