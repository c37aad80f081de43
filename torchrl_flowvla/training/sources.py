"""Batch sources for the Trainer: ``sample()`` plus a checkpointable generator state."""

from __future__ import annotations

from typing import Protocol

import torch
from tensordict import TensorDictBase

from torchrl_flowvla._checks import is_int

__all__ = ["BatchSource", "RandomBatches", "EpochBatches"]


class BatchSource(Protocol):
    """What the Trainer draws batches from: ``sample()``, plus a checkpointable state."""

    def sample(self): ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class _InMemory:
    def __init__(self, data: TensorDictBase, batch_size: int, *, seed: int, device=None):
        if data.batch_dims != 1 or data.shape[0] < 1:
            raise ValueError(f"data must be a non-empty [N] tensordict, got {tuple(data.shape)}")
        if not is_int(batch_size) or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        self.data, self.batch_size, self.device = data, batch_size, device
        self.generator = torch.Generator().manual_seed(int(seed))

    def _out(self, batch: TensorDictBase) -> TensorDictBase:
        return batch if self.device is None else batch.to(self.device)


class RandomBatches(_InMemory):
    """Uniform random rows (with replacement) of an in-memory dataset ``[N]``.

    Draws ``torch.randint(N, (batch_size,))`` from its own ``torch.Generator`` (seeded with
    ``seed``), so the global RNG is never touched and a checkpoint resumes the exact sequence.
    """

    def sample(self) -> TensorDictBase:
        idx = torch.randint(self.data.shape[0], (self.batch_size,), generator=self.generator)
        return self._out(self.data[idx])

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


class EpochBatches(_InMemory):
    """Epochs over an in-memory dataset ``[N]``: each epoch a fresh ``randperm(N)`` from its
    own generator, cut into ``N // batch_size`` batches (the last partial batch dropped).

    The state is the generator's state at the start of the current epoch plus the position in
    it, so a checkpoint resumes mid-epoch exactly.
    """

    def __init__(self, data: TensorDictBase, batch_size: int, *, seed: int, device=None):
        super().__init__(data, batch_size, seed=seed, device=device)
        self.steps_per_epoch = max(1, data.shape[0] // batch_size)
        self._new_epoch()

    def _new_epoch(self) -> None:
        self._epoch_state = self.generator.get_state()
        self._perm = torch.randperm(self.data.shape[0], generator=self.generator)
        self._position = 0

    def sample(self) -> TensorDictBase:
        if self._position >= self.steps_per_epoch:
            self._new_epoch()
        i, bs = self._position, self.batch_size
        self._position += 1
        return self._out(self.data[self._perm[i * bs : (i + 1) * bs]])

    def state_dict(self) -> dict:
        return {"epoch_generator": self._epoch_state, "position": self._position}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["epoch_generator"])
        self._new_epoch()
        self._position = int(state["position"])
