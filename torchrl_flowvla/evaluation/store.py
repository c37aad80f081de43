"""A cell's files on disk: its identity (``eval_config.json``), its episode rows
(``episodes.jsonl``, one per finished episode, checked by :func:`valid_row`) and the
quarantine of a corrupt cell."""

from __future__ import annotations

import os
import time
import warnings
from pathlib import Path

from torchrl_flowvla.evaluation.config import EvalConfig

__all__ = ["IDENTITY", "JSONL", "ROW_FIELDS", "quarantine", "valid_row"]

JSONL = "episodes.jsonl"
IDENTITY = "eval_config.json"


#: the fields and types every episode row has
ROW_FIELDS = {"suite": str, "task": int, "init_index": int, "fs": int, "success": bool}


def valid_row(row, config: EvalConfig) -> bool:
    """Whether ``row`` is a well-formed episode row of ``config`` (its fields typed, its fs
    and job among the config's)."""
    if not isinstance(row, dict):
        return False
    for name, kind in ROW_FIELDS.items():
        value = row.get(name)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            return False
    return row["fs"] in config.fs and row.get("r", config.replan) == config.replan


def quarantine(directory: Path, why: str) -> Path:
    """Moves a corrupt cached cell's files aside (``<dir>/corrupt-<time>/``), with a
    warning, so it is recomputed; returns where they went."""
    aside = directory / f"corrupt-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    aside.mkdir(parents=True, exist_ok=True)
    for name in (IDENTITY, JSONL):
        if (directory / name).exists():
            os.replace(directory / name, aside / name)
    warnings.warn(f"{directory}: {why}; refused, moved to {aside} and recomputed", stacklevel=3)
    return aside
