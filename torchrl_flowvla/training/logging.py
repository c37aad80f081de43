"""Loggers: TorchRL's CSVLogger by default, WandbLogger (offline) when asked."""

from __future__ import annotations

import os

__all__ = ["make_logger"]

LOGGERS = ("csv", "wandb", "none")


def make_logger(
    kind: str, exp_name: str, log_dir: str | os.PathLike, *, project: str = "torchrl_flowvla"
):
    """Returns a TorchRL logger (``log_scalar(name, value, step)``) or None for ``kind="none"``.

    ``"wandb"`` always runs offline: nothing leaves the machine; sync later with ``wandb sync``.
    """
    if kind not in LOGGERS:
        raise ValueError(f"unknown logger {kind!r}; known: {list(LOGGERS)}")
    if kind == "none":
        return None
    if kind == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name=exp_name, log_dir=str(log_dir))
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ImportError("logger=wandb needs the wandb extra: pip install -e '.[wandb]'") from None
    from torchrl.record.loggers import WandbLogger

    os.environ.setdefault("WANDB_MODE", "offline")
    return WandbLogger(exp_name=exp_name, offline=True, save_dir=str(log_dir), project=project)
