"""The tabletop pipeline's cache keys: a run's (everything that changes its weights) and a
cell's (its evaluation's identity), both :func:`~torchrl_flowvla.io.digest`."""

from __future__ import annotations

from collections.abc import Mapping

from omegaconf import DictConfig, OmegaConf

from torchrl_flowvla.components import schedule_spec
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.experiments.schema import TabletopRunConfig
from torchrl_flowvla.io import (
    digest,
)

#: the keys of each hashed section when the first runs were cached: they always hash
HASHED_SINCE_THE_FIRST_RUNS = {
    "policy": (
        "H", "model_action_dim", "supervise_padded", "cameras", "encoder_width",
        "tokens_per_camera", "language_layers", "d_model", "depth", "heads", "mlp_dim",
        "dropout", "fs", "normalization", "drop",
    ),
    "train": (
        "steps", "batch_size", "lr", "final_lr", "warmup_steps", "backbone_lr_mult",
        "weight_decay", "clip_grad", "ema_decay", "grad_accum", "amp", "compile", "log_every",
        "checkpoint_every", "keep_last", "seed", "prefetch",
    ),
    "data": ("suites", "tasks", "n_per_task", "holdout", "split_seed"),
}  # fmt: skip


# -- the cache keys --------------------------------------------------------------------------
def run_key(cfg: DictConfig, dataset: Mapping) -> str:
    """Config hash of everything that changes the trained weights."""
    keep = {k: OmegaConf.to_container(cfg[k], resolve=True) for k in ("policy", "train", "data")}
    keep["schedule"] = schedule_spec(cfg.schedule)
    for name in ("path", "write_if_missing", "image_size", "action_dim"):
        keep["data"].pop(name)
    keep["data"].pop("suite_version", None)  # the dataset's config records both
    keep["data"].pop("dart_noise", None)
    keep["train"].pop("stop_after")
    keep["train"].pop("keep_every", None)  # which checkpoints stay on disk, not the weights
    keep["train"].pop("tune_malloc", None)  # where the host's memory comes from, not the weights
    if keep["data"].get("early_steps", 0) == 0 or keep["data"].get("early_weight", 1) == 1:
        keep["data"].pop("early_steps", None)  # either one at its off value: weighting off
        keep["data"].pop("early_weight", None)
    # a key added after the first runs hashes only off its schema default, so every earlier
    # run keeps its key (the levers, the loader's options, TrainerConfig's betas and eps)
    defaults = OmegaConf.to_container(OmegaConf.structured(TabletopRunConfig))
    for section, first in HASHED_SINCE_THE_FIRST_RUNS.items():
        for name in [n for n in keep[section] if n not in first]:
            if keep[section][name] == defaults[section][name]:
                keep[section].pop(name)
    keep["dataset"] = dict(dataset)
    return digest(keep)


def cell_key(config: EvalConfig, label: Mapping | None = None) -> str:
    """A cell's folder name: its EvalConfig identity, with the rows' label when given (the
    studies' cells; the recipe's own cell is keyed by its EvalConfig alone)."""
    if label is None:
        return digest(config.identity())
    return digest({"eval": config.identity(), "label": dict(label)})
