"""What every result records besides its rows: the machine, the thread count and the
versions (:func:`environment_record`), and what a run's results.json says of it: its training
time (:func:`training_seconds`) and its demos' suite version (:func:`run_suite_version`)."""

from __future__ import annotations

import json
from pathlib import Path

import torch

__all__ = ["environment_record", "run_suite_version", "training_seconds"]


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


def run_suite_version(run_dir: str | Path) -> int | None:
    """The suite version of a tabletop_vla run's demos: its results.json's (1 when it names
    none, as every run before version 2), or None before it has one."""
    path = Path(run_dir) / "results.json"
    return int(json.loads(path.read_text()).get("suite_version", 1)) if path.exists() else None
