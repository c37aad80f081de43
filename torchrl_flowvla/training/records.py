"""What every result records besides its rows: the machine, the thread count and the
versions (:func:`environment_record`), and a run's training time (:func:`training_seconds`)."""

from __future__ import annotations

import torch

__all__ = ["environment_record", "training_seconds"]


def environment_record() -> dict:
    """What a result depends on besides its config: the torch thread count and the
    versions of Python and the numeric stack (recorded in every ``results.json``; CPU
    training is not bit-identical across thread counts and instruction sets)."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    versions = {"python": platform.python_version()}
    for name in ("torch", "torchrl", "tensordict", "mujoco", "dm-control", "numpy"):
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = None
    return {
        "threads": torch.get_num_threads(),
        "machine": platform.machine(),
        "versions": versions,
    }


def training_seconds(results: dict) -> float:
    """A run's training time from its results.json: ``train_seconds`` (summed over every
    resume) when recorded, else the last invocation's ``wall_seconds`` (older runs)."""
    value = results.get("train_seconds")
    if value is None:
        value = results.get("wall_seconds")
    return float(value or 0.0)
