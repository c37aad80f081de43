"""Trainer checkpoints: safe loading (:func:`load_checkpoint`, ``weights_only``), the RNG
states they carry, and the config difference a resume is refused on."""

from __future__ import annotations

import pickle
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["CheckpointError", "config_diff", "load_checkpoint", "rng_state", "set_rng_state"]


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt, unsafe, or from another model or config."""


def rng_state() -> dict:
    np_state = np.random.get_state()
    py_state = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]],
        "python": [py_state[0], list(py_state[1]), py_state[2]],
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    kind, keys, *rest = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), *rest))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def load_checkpoint(path: str | Path) -> dict:
    """Loads a Trainer checkpoint with ``torch.load(weights_only=True)``: never unpickles code.
    A checkpoint holding a pickled callable (or anything but tensors and plain containers),
    or a corrupt file, raises :class:`CheckpointError`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if "global" not in str(err).lower():  # "unsupported GLOBAL": a pickled callable
            raise CheckpointError(f"{path} is not a readable checkpoint ({err})") from None
        raise CheckpointError(
            f"{path} holds objects other than tensors and plain containers (e.g. a pickled "
            "callable); refusing to unpickle code: "
            + next((ln for ln in str(err).splitlines() if "GLOBAL" in ln.upper()), "")
        ) from None
    except Exception as err:  # noqa: BLE001 - truncated, zeroed, not a zip file, ...
        raise CheckpointError(f"{path} is not a readable checkpoint ({err})") from None
    need = {"step", "model", "optimizer", "scheduler", "rng", "config"}
    if not isinstance(ckpt, dict) or need - set(ckpt):
        missing = sorted(need - set(ckpt)) if isinstance(ckpt, dict) else sorted(need)
        raise CheckpointError(f"{path} is not a Trainer checkpoint: it lacks {missing}")
    return ckpt


def config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = []
        for key in sorted(set(a) | set(b), key=str):
            out += config_diff(a.get(key, "<absent>"), b.get(key, "<absent>"), f"{prefix}{key}.")
        return out
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        a, b = list(a), list(b)
    return [] if a == b else [f"{prefix[:-1]}: checkpoint {a!r} != now {b!r}"]
