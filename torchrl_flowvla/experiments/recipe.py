"""The scaffolding every recipe shares: the Hydra main, the run's preamble and its results
writer.

A recipe's ``main`` reads top to bottom as ``@recipe_main("name", validate)`` over a body
``(cfg, run)``: build data and models, train through the
:class:`~torchrl_flowvla.training.Trainer`, measure, then ``run.write_results(rows)``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.io import write_json
from torchrl_flowvla.training.logging import make_logger
from torchrl_flowvla.training.records import environment_record

__all__ = ["Run", "recipe_main", "start_run"]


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
    preset = cfg.get("preset_name")  # a config composed in-process names its preset
    if preset is None:
        from hydra.core.hydra_config import HydraConfig

        choices = HydraConfig.get().runtime.choices if HydraConfig.initialized() else {}
        preset = choices.get("preset", "?")
    preset = str(preset)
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


def recipe_main(name: str, validate: Callable[[DictConfig], None]):
    """The Hydra main of the experiment ``name`` over ``body(cfg, run)``: its config composed
    from the package (``experiments/conf/<name>/config.yaml`` and its presets), then
    :func:`start_run` (validated before any work), then the body."""

    def wrap(body: Callable[[DictConfig, Run], None]):
        @hydra.main(
            config_path=f"pkg://torchrl_flowvla.experiments.conf.{name}",
            config_name="config",
            version_base="1.3",
        )
        @functools.wraps(body)
        def main(cfg: DictConfig) -> None:
            return body(cfg, start_run(cfg, name, validate))

        return main

    return wrap
