"""bf16 autocast over some submodules of a model only (``TrainerConfig.amp="bf16_encoders"``).

Autocast over a whole training step of the cpu preset's 0.28M policy is 0.67x fp32 on CPU:
its head's matmuls are too small for the casts to pay. Over the camera encoders alone (their
convolutions) it is 1.03-1.05x, and 1.08x with fused AdamW (``benchmarks/README.md``, the
paired step-speed table). :class:`ModuleAutocast` runs chosen modules under autocast through
forward hooks, so the model's structure and its state dict stay as they are, and gives their
outputs back in fp32 to the modules after them.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

__all__ = ["ModuleAutocast"]


class ModuleAutocast:
    """``modules`` run under ``torch.autocast(device_type, dtype)`` inside ``with self:``
    (and only there: an inference copy or an evaluation outside the block runs in fp32);
    each one's tensor output is cast back to fp32. :meth:`remove` takes the hooks off."""

    def __init__(
        self,
        modules: Iterable[nn.Module],
        device_type: str,
        dtype: torch.dtype = torch.bfloat16,
    ) -> None:
        self.modules = list(modules)
        if not self.modules:
            raise ValueError("ModuleAutocast needs at least one module")
        self.device_type, self.dtype = device_type, dtype
        self.active = False
        self._open: list = []  # the autocast contexts of the modules running now
        self._handles = []
        for module in self.modules:
            self._handles.append(module.register_forward_pre_hook(self._enter))
            self._handles.append(module.register_forward_hook(self._exit, always_call=True))

    def __enter__(self) -> ModuleAutocast:
        self.active = True
        return self

    def __exit__(self, *exc) -> None:
        self.active = False
        # a forward that raised before its output existed leaves its context open
        while self._open:
            ctx = self._open.pop()
            if ctx is not None:
                ctx.__exit__(None, None, None)

    def _enter(self, module, args) -> None:
        if not self.active:
            self._open.append(None)
            return
        ctx = torch.autocast(self.device_type, dtype=self.dtype)
        ctx.__enter__()
        self._open.append(ctx)

    def _exit(self, module, args, output):
        ctx = self._open.pop() if self._open else None
        if ctx is None:
            return None
        ctx.__exit__(None, None, None)
        if isinstance(output, torch.Tensor) and output.is_floating_point():
            return output.float()
        return None

    def remove(self) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []

    def __getstate__(self):
        # a deep copy of the model (the EMA's AveragedModel) copies its hooks, and with them
        # this object: the copy's hooks see an inactive autocast with nothing open
        state = dict(self.__dict__)
        state["active"], state["_open"], state["_handles"] = False, [], []
        return state
