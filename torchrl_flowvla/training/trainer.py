"""One ``Trainer`` for every recipe: AdamW groups, warmup-cosine, clipping, EMA, checkpoints.

The Trainer is given a TorchRL ``LossModule`` (its ``forward`` returns ``loss_*`` entries,
summed into the objective), the model's parameter groups, a batch source and a
:class:`TrainerConfig`. It owns the optimizer, the schedule, the EMA of the weights
(``torch.optim.swa_utils.AveragedModel``), logging and checkpoints:

- checkpoints are written atomically (temp file + rename) every ``checkpoint_every`` steps
  and at the end, with a ``last`` pointer and the last ``keep_last`` kept. They hold the
  model, EMA, optimizer, scheduler, step, the torch/numpy/python RNG states, the batch
  source's state, the config and any ``extra`` (e.g. norm stats), all as tensors and plain
  containers, loaded with ``torch.load(weights_only=True)``;
- ``resume=True`` continues from ``last``; on CPU a run killed partway and resumed ends
  with weights bit-identical to an uninterrupted run (tested);
- a checkpoint from another config is refused, naming the fields that differ.

DDP: under ``torchrun`` (``WORLD_SIZE > 1``) the loss is wrapped in
``torch.nn.parallel.DistributedDataParallel``, which averages the gradients. Give each
process its own batches by seeding its source with ``seed + rank``. The caller seeds the
global RNG (model init, dropout) before building the model; the Trainer checkpoints it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm.auto import tqdm

from torchrl_flowvla.training.checkpoint import (
    CheckpointError,
    config_diff,
    load_checkpoint,
    rng_state,
    set_rng_state,
)
from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.host import tune_malloc
from torchrl_flowvla.training.prefetch import Prefetcher
from torchrl_flowvla.training.schedules import warmup_cosine
from torchrl_flowvla.training.sources import BatchSource

__all__ = ["Trainer"]


class Trainer:
    """Trains ``loss_module`` on batches from ``source``.

    Args:
        loss_module: a TorchRL ``LossModule``; every ``loss_*`` entry of its output is summed.
        param_groups: ``[{"params": [...], "lr_mult": 0.1, "name": "encoders"}, ...]`` or a
            plain iterable of parameters (one group, ``lr_mult`` 1).
        source: a :class:`BatchSource` (``sample()``, ``state_dict()``, ``load_state_dict()``).
        config: a :class:`TrainerConfig`.

    Keyword Args:
        model: the module whose weights the EMA averages and the checkpoints save
            (default: ``loss_module``).
        out_dir: where ``checkpoints/`` go; None: no checkpoints.
        logger: a TorchRL logger (``log_scalar``) or None.
        extra: plain data saved in every checkpoint and checked on resume (e.g. the model
            config and norm stats).
        device: where batches are moved.
        prefetch: draw the next batch in a background thread (off by default: on this 2-core
            CPU the thread slowed training to 0.6x while loading was 5% of a step).
        progress: show a tqdm bar (loss, lr, steps/s).
        on_step: optional ``callback(step, metrics)`` after each optimizer step.
    """

    def __init__(
        self,
        loss_module: nn.Module,
        param_groups: Iterable,
        source: BatchSource,
        config: TrainerConfig,
        *,
        model: nn.Module | None = None,
        out_dir: str | os.PathLike | None = None,
        logger=None,
        extra: Mapping | None = None,
        device: torch.device | str = "cpu",
        prefetch: bool = False,
        progress: bool = True,
        on_step: Callable[[int, dict], None] | None = None,
    ) -> None:
        if not isinstance(config, TrainerConfig):
            raise TypeError(f"config must be a TrainerConfig, got {type(config).__name__}")
        self.config = config
        self.loss_module = loss_module
        self.model = loss_module if model is None else model
        self.source = source
        self.device = torch.device(device)
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.logger = logger
        self.extra = dict(extra or {})
        self.prefetch = prefetch
        self.progress = progress
        self.on_step = on_step
        self.step = 0
        self.train_seconds = 0.0  # fit() wall time over every resume of this run
        self.history: list[dict] = []
        groups = self._groups(param_groups)
        self.optimizer = torch.optim.AdamW(
            groups,
            betas=config.betas,
            eps=config.eps,
            weight_decay=config.weight_decay,
            fused=config.fused_optimizer or None,  # None: torch's own choice, as before
        )
        self.scheduler = warmup_cosine(
            self.optimizer,
            config.warmup_steps,
            config.steps,
            final_ratio=config.final_lr / config.lr,  # each group ends at final_lr * lr_mult
        )
        self.ema = (
            AveragedModel(
                self.model, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay), use_buffers=True
            )
            if config.ema_decay is not None
            else None
        )
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self._forward = loss_module
        if self.world_size > 1:
            if not torch.distributed.is_initialized():
                raise RuntimeError(
                    "WORLD_SIZE > 1 but torch.distributed is not initialized: launch with "
                    "torchrun and call torch.distributed.init_process_group first"
                )
            self._forward = torch.nn.parallel.DistributedDataParallel(_LossAdapter(loss_module))
        if config.compile:
            targets = getattr(loss_module, "compile_targets", None)
            if callable(targets):  # the tensor-only submodules, in place (see FlowVLAPolicy)
                for module in targets():
                    module.compile()
            else:
                self._forward = torch.compile(self._forward)

    def _groups(self, param_groups) -> list[dict]:
        param_groups = list(param_groups)
        if param_groups and isinstance(param_groups[0], torch.Tensor):
            param_groups = [{"params": param_groups, "lr_mult": 1.0, "name": "all"}]
        groups, seen = [], set()
        for i, group in enumerate(param_groups):
            params = [p for p in group["params"] if p.requires_grad and id(p) not in seen]
            seen |= {id(p) for p in params}
            mult = float(group.get("lr_mult", 1.0))
            if not mult > 0:
                raise ValueError(f"param group {group.get('name', i)!r}: lr_mult must be > 0")
            if params:
                groups.append(
                    {
                        "params": params,
                        "lr": self.config.lr * mult,
                        "name": group.get("name", str(i)),
                    }
                )
        if not groups:
            raise ValueError("the Trainer got no trainable parameters")
        return groups

    # -- checkpoints ------------------------------------------------------------------------
    def _identity(self) -> dict:
        """What a checkpoint must match to resume: the config (less the fields that never
        change the weights) and ``extra``."""
        trainer = {k: v for k, v in self.config.to_dict().items() if k not in _NOT_IDENTITY}
        return {"trainer": trainer, **self.extra}

    def checkpoint_dir(self) -> Path:
        if self.out_dir is None:
            raise CheckpointError("this Trainer has no out_dir, so it writes no checkpoints")
        return self.out_dir / "checkpoints"

    def save_checkpoint(self, source_state: dict | None = None) -> Path:
        """Writes ``ckpt-<step>.pt`` atomically, points ``last`` at it, keeps the last k."""
        directory = self.checkpoint_dir()
        directory.mkdir(parents=True, exist_ok=True)
        state = {
            "step": self.step,
            "model": self.model.state_dict(),
            "ema": None if self.ema is None else self.ema.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": {**rng_state(), "loss": self._loss_generator_state()},
            "source": source_state if source_state is not None else self._source_state(),
            "config": self._identity(),
            "history": self.history,
            "train_seconds": self.train_seconds,
        }
        path = directory / f"ckpt-{self.step:08d}.pt"
        tmp = path.with_name(f".{path.name}.tmp")
        tmp_pointer = directory / ".last.tmp"
        try:  # a full disk (EFBIG, ENOSPC) leaves the previous checkpoint and pointer
            torch.save(state, tmp)
            os.replace(tmp, path)
            tmp_pointer.write_text(path.name)
            os.replace(tmp_pointer, directory / "last")
        except (OSError, RuntimeError) as err:  # torch reports a full disk as a RuntimeError
            tmp.unlink(missing_ok=True)
            tmp_pointer.unlink(missing_ok=True)
            raise OSError(
                f"writing the checkpoint {path} failed ({err}): is the disk full or a "
                "file-size limit reached? The previous checkpoint and 'last' are untouched"
            ) from err
        except BaseException:
            tmp.unlink(missing_ok=True)
            tmp_pointer.unlink(missing_ok=True)
            raise
        every = self.config.keep_every
        for old in sorted(directory.glob("ckpt-*.pt"))[: -self.config.keep_last]:
            if every is not None and int(old.stem.split("-")[1]) % every == 0:
                continue  # kept for the success-against-training-time curve
            old.unlink()
        return path

    def _loss_generator(self) -> torch.Generator | None:
        gen = getattr(self.loss_module, "generator", None)
        return gen if isinstance(gen, torch.Generator) else None

    def _loss_generator_state(self):
        gen = self._loss_generator()
        return None if gen is None else gen.get_state()

    def _source_state(self) -> dict:
        return self.source.state_dict() if hasattr(self.source, "state_dict") else {}

    def last_checkpoint(self) -> Path:
        pointer = self.checkpoint_dir() / "last"
        if not pointer.is_file():
            raise CheckpointError(
                f"resume=true but {self.checkpoint_dir()} holds no checkpoint (no 'last' pointer)"
            )
        return self.checkpoint_dir() / pointer.read_text().strip()

    def resume(self, path: str | Path | None = None) -> int:
        """Restores everything from ``path`` (default: ``last``); returns the step."""
        ckpt = load_checkpoint(self.last_checkpoint() if path is None else path)
        now = self._identity()
        differences = config_diff(_with_later_defaults(ckpt["config"], now), now)
        if differences:
            raise CheckpointError(
                "the checkpoint is from another model or config: " + "; ".join(differences)
            )
        try:
            self.model.load_state_dict(ckpt["model"])
            if self.ema is not None:
                self.ema.load_state_dict(ckpt["ema"])
        except (RuntimeError, KeyError, TypeError) as err:
            raise CheckpointError(
                f"the checkpoint's weights do not fit this model: {err}"
            ) from None
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        set_rng_state(ckpt["rng"])
        if self._loss_generator() is not None and ckpt["rng"].get("loss") is not None:
            self._loss_generator().set_state(ckpt["rng"]["loss"])
        if hasattr(self.source, "load_state_dict") and ckpt.get("source") is not None:
            self.source.load_state_dict(ckpt["source"])
        self.step = int(ckpt["step"])
        self.history = list(ckpt.get("history", []))
        self.train_seconds = float(ckpt.get("train_seconds", 0.0))  # older checkpoints: 0
        return self.step

    # -- training ---------------------------------------------------------------------------
    def _loss(self, batch) -> tuple[torch.Tensor, dict]:
        out = self._forward(batch)
        if isinstance(out, tuple):  # the DDP adapter returns (loss, metrics)
            return out
        return _sum_losses(out)

    def fit(self, *, stop_after: int | None = None) -> list[dict]:
        """Trains until ``config.steps`` (or ``stop_after`` more steps, for tests)."""
        cfg = self.config
        if cfg.tune_malloc:
            tune_malloc()  # glibc's thresholds fixed: no page faults in a step's tensors
        prefetcher = Prefetcher(self.source, self.prefetch)
        bar = tqdm(
            total=cfg.steps, initial=self.step, desc="train", unit="step", disable=not self.progress
        )
        source_state = self._source_state()
        start, start_step, budget = time.perf_counter(), self.step, stop_after
        spent_before = self.train_seconds
        autocast = (
            torch.autocast(self.device.type, dtype=torch.bfloat16)
            if cfg.amp == "bf16"
            else contextlib.nullcontext()
        )
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        self.loss_module.train()
        try:
            while self.step < cfg.steps and (budget is None or budget > 0):
                self.optimizer.zero_grad(set_to_none=True)
                for _ in range(cfg.grad_accum):
                    batch, source_state = prefetcher.next()
                    batch = batch.to(self.device)
                    with autocast:
                        loss, terms = self._loss(batch)
                    (loss / cfg.grad_accum).backward()
                if cfg.clip_grad is not None:
                    terms["grad_norm"] = torch.nn.utils.clip_grad_norm_(params, cfg.clip_grad)
                # the one host sync per step: a non-finite loss never reaches the weights
                value = float(loss.detach())
                if not math.isfinite(value):
                    raise FloatingPointError(f"non-finite loss {value} at step {self.step}")
                self.optimizer.step()
                self.scheduler.step()
                if self.ema is not None:
                    self.ema.update_parameters(self.model)
                self.step += 1
                if budget is not None:
                    budget -= 1
                metrics = {"loss": value, "lr": self.optimizer.param_groups[0]["lr"]}
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    # the other terms are read back only when logged
                    metrics.update({k: float(v) for k, v in terms.items()})
                    rate = (self.step - start_step) / max(time.perf_counter() - start, 1e-9)
                    row = {"step": self.step, **metrics, "loss": value, "steps_per_s": rate}
                    self.history.append(row)
                    bar.set_postfix(
                        loss=f"{row['loss']:.4f}", lr=f"{row['lr']:.2e}", sps=f"{rate:.1f}"
                    )
                    if self.logger is not None:
                        for name, v in row.items():
                            if name != "step":
                                self.logger.log_scalar(f"train/{name}", v, step=self.step)
                if self.on_step is not None:
                    self.on_step(self.step, metrics)
                bar.update(1)
                self.train_seconds = spent_before + time.perf_counter() - start
                if (
                    self.out_dir is not None
                    and self._is_main
                    and (self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps)
                ):
                    self.save_checkpoint(source_state)
        finally:
            bar.close()
            prefetcher.close()
        return self.history

    @property
    def _is_main(self) -> bool:
        return int(os.environ.get("RANK", "0")) == 0

    def inference_model(self) -> nn.Module:
        """The weights to evaluate and ship: the EMA's averaged model, or the model itself."""
        return self.model if self.ema is None else self.ema.module


#: TrainerConfig fields a checkpoint need not match: they never change the weights (which
#: checkpoints stay on disk; where the host's memory comes from)
_NOT_IDENTITY = ("keep_every", "tune_malloc")


def _with_later_defaults(saved: dict, now: dict) -> dict:
    """A checkpoint's identity ``saved`` read as the Trainer's identity ``now`` is: the
    TrainerConfig fields added after it was written (it lacks them) at their defaults, which
    is what the Trainer did before they existed, and without the fields outside the identity."""
    trainer, current = saved.get("trainer"), now.get("trainer")
    if not isinstance(trainer, dict) or not isinstance(current, dict):
        return saved
    defaults = {
        f.name: f.default
        for f in dataclasses.fields(TrainerConfig)
        if f.default is not dataclasses.MISSING
    }
    trainer = {k: v for k, v in trainer.items() if k not in _NOT_IDENTITY}
    later = {k: defaults[k] for k in current if k not in trainer and k in defaults}
    return {**saved, "trainer": {**trainer, **later}}


class _LossAdapter(nn.Module):
    """Returns ``(summed loss, detached terms)`` so DDP sees a tensor output."""

    def __init__(self, loss_module: nn.Module) -> None:
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch):
        return _sum_losses(self.loss_module(batch))


def _sum_losses(out) -> tuple[torch.Tensor, dict]:
    """The objective (sum of the ``loss_*`` entries) and every scalar entry, detached (still
    tensors: the Trainer reads them back only on logging steps)."""
    names = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss")]
    if not names:
        raise ValueError(f"the loss module returned no 'loss_*' entry: {list(out.keys())}")
    loss = sum(out.get(k) for k in names)
    terms = {k: out.get(k).detach() for k in out.keys() if isinstance(k, str)}
    return loss, terms
