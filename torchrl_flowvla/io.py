"""Package-level I/O: atomic writes (a killed run never leaves a half-written file), JSON and
figure writers, results rows, and the one :class:`DatasetError` of the package."""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = [
    "digest",
    "DatasetError",
    "atomic_write_text",
    "atomic_write_bytes",
    "write_json",
    "save_figure",
    "result_row",
]


class DatasetError(ValueError):
    """A dataset (MNIST, CIFAR-10, tabletop demos) that is missing, corrupt, or not what the
    caller asked for. The message says what is wrong and how to get the data."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Writes ``data`` to a temporary file beside ``path``, fsyncs it, then renames it over."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Atomic, indented JSON; NaN/inf are refused rather than written as invalid JSON."""
    return atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def save_figure(fig, path: str | os.PathLike, **kwargs) -> Path:
    """Saves a matplotlib figure atomically (PNG by the file suffix)."""
    import io

    buf = io.BytesIO()
    fmt = Path(path).suffix.lstrip(".") or "png"
    fig.savefig(buf, format=fmt, **kwargs)
    return atomic_write_bytes(path, buf.getvalue())


def result_row(experiment: str, metric: str, value, **fields) -> dict:
    """One measured cell for ``results.json``. It always names the decoding and execution knobs
    ``fs``, ``r`` and ``H`` plus ``schedule`` and ``seed`` (``None`` where they do not apply),
    and refuses a non-finite value."""
    values = value if isinstance(value, list | tuple) else [value]
    if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
        raise FloatingPointError(f"{experiment}/{metric} {fields}: non-finite or non-numeric value")
    row = {"experiment": experiment, "metric": metric, "schedule": None, "seed": None}
    row.update({"fs": None, "r": None, "H": None})
    row.update(fields)
    row["value"] = value
    return row


def digest(obj: Any, length: int = 12) -> str:
    """The cache key of ``obj`` (a JSON-serializable value): the first ``length`` hex digits
    of the SHA-256 of its canonical JSON (sorted keys). Every run and cell folder is named by
    it, so its form never changes."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:length]
