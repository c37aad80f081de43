"""``digest``: the one hash behind every cache key (runs, cells, studies).

A key is the first 12 hex digits of the SHA-256 of the canonical JSON (sorted keys) of what
the cached result depends on. Every committed run and cell folder is named by it, so its
form never changes.
"""

from __future__ import annotations

import hashlib
import json

__all__ = ["digest"]


def digest(obj, length: int = 12) -> str:
    """The cache key of ``obj`` (a JSON-serializable value): ``length`` hex digits."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:length]
