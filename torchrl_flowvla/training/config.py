"""The Trainer's config: :class:`TrainerConfig` (optimization, schedule, bookkeeping)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

from torchrl_flowvla._fields import DictFields

__all__ = ["AMP_MODES", "TrainerConfig"]

AMP_MODES = (None, "bf16")


def _positive(name, value, *, integer=False, allow_zero=False):
    ok_type = isinstance(value, int) if integer else isinstance(value, int | float)
    if isinstance(value, bool) or not ok_type or not math.isfinite(float(value)):
        raise ValueError(f"TrainerConfig.{name} must be a finite number, got {name}={value!r}")
    if value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"TrainerConfig.{name} must be {bound}, got {name}={value!r}")


@dataclasses.dataclass(frozen=True)
class TrainerConfig(DictFields):
    """Optimization, schedule and bookkeeping. Defaults are the paper's VLA values.

    ``lr`` is the peak learning rate; a group's rate is ``lr * lr_mult`` (the encoders use
    ``backbone_lr_mult``). ``warmup_steps`` linear warmup, then cosine to ``final_lr``
    (scaled by the same multiplier). ``ema_decay`` None disables the EMA. ``amp``: one of
    :data:`AMP_MODES` (``"bf16"``: autocast over the whole step); ``fused_optimizer``:
    ``AdamW(fused=True)``, one kernel over every parameter (on CPU, 1.02-1.03x a step of the
    cpu preset; with ``amp="bf16"``, 1.41-1.43x a training: benchmarks/README.md).
    ``tune_malloc`` (on by default): :meth:`Trainer.fit` first fixes glibc's malloc
    thresholds for the process (:func:`~torchrl_flowvla.training.host.tune_malloc`), which
    spares a CPU step thousands of page faults; it never changes what is computed, and it is
    not part of any run key.
    """

    LIST_FIELDS = ("betas",)  # to_dict's lists (not a field)

    steps: int
    lr: float = 1e-4
    final_lr: float = 1e-5
    warmup_steps: int = 1000
    backbone_lr_mult: float = 0.1
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    weight_decay: float = 1e-10
    clip_grad: float | None = 1.0
    ema_decay: float | None = 0.99
    grad_accum: int = 1
    amp: str | None = None
    compile: bool = False
    fused_optimizer: bool = False
    tune_malloc: bool = True
    log_every: int = 50
    checkpoint_every: int = 1000
    keep_last: int = 2
    seed: int = 0
    keep_every: int | None = None  # also keep every checkpoint at a multiple of this step

    def __post_init__(self) -> None:
        _positive("steps", self.steps, integer=True)
        _positive("lr", self.lr)
        _positive("final_lr", self.final_lr, allow_zero=True)
        _positive("warmup_steps", self.warmup_steps, integer=True, allow_zero=True)
        if self.warmup_steps > self.steps:
            raise ValueError(
                f"TrainerConfig.warmup_steps ({self.warmup_steps}) is longer than training "
                f"(steps={self.steps})"
            )
        _positive("backbone_lr_mult", self.backbone_lr_mult)
        _positive("eps", self.eps)
        _positive("weight_decay", self.weight_decay, allow_zero=True)
        if self.clip_grad is not None:
            _positive("clip_grad", self.clip_grad)
        if self.ema_decay is not None and not (
            isinstance(self.ema_decay, int | float) and 0.0 < self.ema_decay < 1.0
        ):
            raise ValueError(f"TrainerConfig.ema_decay must be in (0, 1), got {self.ema_decay!r}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(
                f"TrainerConfig.betas must be two values in [0, 1), got {self.betas!r}"
            )
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        for name in ("grad_accum", "log_every", "checkpoint_every", "keep_last"):
            _positive(name, getattr(self, name), integer=True)
        if self.keep_every is not None:
            _positive("keep_every", self.keep_every, integer=True)
        for name in ("fused_optimizer", "tune_malloc"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"TrainerConfig.{name} must be true or false, got {getattr(self, name)!r}"
                )
        if self.amp not in AMP_MODES:
            raise ValueError(f"TrainerConfig.amp must be one of {AMP_MODES}, got {self.amp!r}")

    @classmethod
    def from_section(cls, section: Mapping, **fields) -> TrainerConfig:
        """From a recipe's ``train`` section, whose keys are this dataclass's field names
        (every recipe uses the same ones): the fields it names, then ``fields`` over them;
        the section's other keys (its batch size, epochs, seeds) are the recipe's own. A
        field neither names takes its default here."""
        names = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in dict(section).items() if k in names}
        values.update(fields)
        if "betas" in values:
            values["betas"] = tuple(values["betas"])
        return cls(**values)
