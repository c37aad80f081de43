"""The scaffolding every recipe shares: the Hydra preamble and the results writer.

A recipe's ``main`` reads top to bottom as: ``run = start_run(cfg, "name", validate)``, build
data and models, train through the :class:`~torchrl_flowvla.training.Trainer`, measure, then
``run.write_results(rows)``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.io import write_json
from torchrl_flowvla.training.logging import make_logger

__all__ = ["Run", "start_run", "environment_record"]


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


@dataclasses.dataclass
class Run:
    """One recipe invocation: its name, preset, output folder, device, logger and clock."""

    name: str
    preset: str
    cfg: DictConfig
    out_dir: Path
    device: torch.device
    logger: object
    start: float

    @property
    def elapsed(self) -> float:
        return time.time() - self.start

    def write_results(self, rows: list[dict], **extra) -> Path:
        """``out_dir/results.json`` (atomic): experiment, preset, the resolved config, the
        wall time and one row per measured cell (each names fs, r, H, schedule, seed)."""
        return write_json(
            self.out_dir / "results.json",
            {
                "experiment": self.name,
                "preset": self.preset,
                **environment_record(),
                **extra,
                "config": OmegaConf.to_container(self.cfg, resolve=True),
                "wall_time_s": self.elapsed,
                "rows": rows,
            },
        )


def start_run(cfg: DictConfig, name: str, validate: Callable[[DictConfig], None]) -> Run:
    """Validates ``cfg`` before any work (naming a bad value), sets ``cfg.threads`` torch
    threads when given, then makes ``out_dir``, the device and the logger (CSV by default,
    wandb offline when asked)."""
    OmegaConf.set_struct(cfg, False)
    preset = str(cfg.get("_preset", "?"))  # a config composed in-process names its preset
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            preset = HydraConfig.get().runtime.choices.get("preset", "?")
    except ImportError:  # pragma: no cover - hydra is a dependency
        pass
    cfg._preset = preset
    validate(cfg)
    threads = cfg.get("threads")
    if threads is not None:
        if not is_int(threads) or threads < 1:
            raise ValueError(f"threads must be an integer >= 1 or null, got {threads!r}")
        torch.set_num_threads(threads)
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return Run(
        name=name,
        preset=preset,
        cfg=cfg,
        out_dir=out_dir,
        device=torch.device(cfg.device),
        logger=make_logger(cfg.logger, name, out_dir / "logs"),
        start=time.time(),
    )


def training_seconds(results: dict) -> float:
    """A run's training time from its results.json: ``train_seconds`` (summed over every
    resume) when recorded, else the last invocation's ``wall_seconds`` (older runs)."""
    value = results.get("train_seconds")
    if value is None:
        value = results.get("wall_seconds")
    return float(value or 0.0)
