"""What the package's command lines share: ``key=value`` options and loading a policy."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from omegaconf import OmegaConf

from torchrl_flowvla.policies import FlowVLAPolicy, SchemaError

__all__ = ["parse_options", "load_policy"]


def parse_options(argv: list[str], options: Mapping) -> dict:
    """``key=value`` arguments over the defaults ``options``. An unknown key is refused by
    name; a ``checkpoint`` option, when there is one, is required and must exist."""
    given = OmegaConf.to_container(OmegaConf.from_cli(argv), resolve=True)
    unknown = sorted(set(given) - set(options))
    if unknown:
        raise SystemExit(f"unknown option(s) {unknown}; the options are {sorted(options)}")
    opts = {**options, **given}
    if "checkpoint" in options:
        if not opts["checkpoint"]:
            raise SystemExit("checkpoint=PATH is required (a policy.pt written by a recipe)")
        if not Path(opts["checkpoint"]).exists():
            raise SystemExit(f"checkpoint={opts['checkpoint']} does not exist")
    return opts


def load_policy(checkpoint: str | Path, device: str = "cpu") -> FlowVLAPolicy:
    """A ``policy.pt`` (:meth:`FlowVLAPolicy.save`), or a Trainer checkpoint of a FlowVLAPolicy
    (its EMA weights when it has them: what the recipes ship), loaded without unpickling code."""
    try:
        raw = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - corrupt, truncated or unsafe
        raise SchemaError(f"cannot load the checkpoint {checkpoint}: {err}") from err
    if isinstance(raw, dict) and {"model", "config"} <= set(raw) and "policy" in raw["config"]:
        from torchrl_flowvla.training.trainer import load_checkpoint

        raw = load_checkpoint(checkpoint)
        if raw.get("ema") is not None:
            state = {
                k.removeprefix("module."): v for k, v in raw["ema"].items() if k != "n_averaged"
            }
        else:
            state = raw["model"]
        raw = {"config": raw["config"]["policy"], "state_dict": state}
    return FlowVLAPolicy.from_checkpoint(raw, device=device)
