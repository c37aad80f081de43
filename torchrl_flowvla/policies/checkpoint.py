"""Loading a trained policy from disk without executing code.

``load_policy`` reads a ``policy.pt`` (:meth:`FlowVLAPolicy.save`) or a Trainer checkpoint of
a FlowVLAPolicy (its EMA weights when it has them: what the recipes ship), always with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from torchrl_flowvla.policies.flow_vla import FlowVLAPolicy
from torchrl_flowvla.policies.modules import SchemaError

__all__ = ["load_policy"]


def load_policy(checkpoint: str | Path, device: str = "cpu") -> FlowVLAPolicy:
    """The policy saved at ``checkpoint``: a ``policy.pt``, or a Trainer checkpoint (EMA
    weights when present, else the model's). A corrupt, truncated or code-carrying file
    raises :class:`SchemaError` naming it."""
    try:
        raw = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - corrupt, truncated or unsafe
        raise SchemaError(f"cannot load the checkpoint {checkpoint}: {err}") from err
    trainer = {"step", "model", "optimizer", "scheduler", "rng", "config"}
    if isinstance(raw, dict) and trainer <= set(raw) and "policy" in raw["config"]:
        if raw.get("ema") is not None:
            state = {
                k.removeprefix("module."): v for k, v in raw["ema"].items() if k != "n_averaged"
            }
        else:
            state = raw["model"]
        raw = {"config": raw["config"]["policy"], "state_dict": state}
    return FlowVLAPolicy.from_checkpoint(raw, device=device)
