"""Deterministic record tokens: md5 hex digests of fixed strings."""

from __future__ import annotations

import hashlib


def token(*parts: object) -> str:
    """The 32-hex-digit md5 of ``parts`` joined by '/' (``str`` of each part)."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()
