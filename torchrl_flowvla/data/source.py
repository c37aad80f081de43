"""What a demo dataset offers the training path: the :class:`DemoSource` protocol.

:class:`~torchrl_flowvla.data.tabletop_dataset.TabletopDemos` (the tabletop writer's
datasets), :class:`~torchrl_flowvla.data.lerobot_format.LeRobotDemos` (local LeRobot
roots) and :class:`~torchrl_flowvla.data.recording.RecordedDemos` (episodes recorded from an
env) all satisfy it: ``storage`` holds the steps back to back (canonical VLA keys, plus
``episode``, ``task_id``, ``init_index`` and ``step``), and ``manifest`` has ``config``
(``image_size``, ``state_dim``, ``action_dim``), one row per episode (``suite``, ``task``,
``task_id``, ``episode``, ``start``, ``length``) and ``instructions`` by task id.
:class:`DemoSourceMixin` gives a source its length, episode count, instruction lookup and
:class:`~torchrl_flowvla.data.chunk_loader.ChunkLoader`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from torchrl_flowvla.data.chunk_loader import ChunkLoader, StepSource

__all__ = ["DemoSource", "DemoSourceMixin"]


@runtime_checkable
class DemoSource(StepSource, Protocol):
    """A dataset the recipes train from (see the module docstring for the layout): a
    :class:`~torchrl_flowvla.data.chunk_loader.StepSource` that makes its own loader."""

    def chunk_loader(self, horizon: int, batch_size: int, **kwargs) -> ChunkLoader: ...


class DemoSourceMixin:
    """The methods every :class:`DemoSource` shares, over ``manifest`` and ``storage``."""

    manifest: dict

    def __len__(self) -> int:
        return int(self.manifest["committed_steps"])

    @property
    def num_episodes(self) -> int:
        return len(self.manifest["episodes"])

    def instruction(self, tid: int) -> str:
        return self.manifest["instructions"][str(int(tid))]

    def chunk_loader(self, horizon: int, batch_size: int, **options) -> ChunkLoader:
        """A :class:`ChunkLoader` of ``horizon``-step action chunks, ``batch_size`` a batch;
        ``options`` are its keyword arguments (``seed``, ``sampling``, ``episodes``, and
        the :class:`~torchrl_flowvla.data.chunk_loader.LoaderOptions` fields)."""
        return ChunkLoader(self, horizon, batch_size, **options)
