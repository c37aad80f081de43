"""Datasets: the tabletop demos (writer, dataset, chunk loader), LeRobot-format roots,
recorded episodes, the toy and MNIST data. Every dataset the recipes train from is a
:class:`DemoSource`.

The names below are loaded on first use (PEP 562), so importing this package imports no
optional dependency (``datasets``, ``av``) and no MuJoCo.
"""

from __future__ import annotations

from torchrl_flowvla._lazy import lazy_exports

#: public name -> the module that defines it
_EXPORTS = {
    "ChunkLoader": "chunk_loader",
    "LoaderOptions": "chunk_loader",
    "split_episodes": "chunk_loader",
    "augment_images": "chunk_loader",
    "DemoSource": "source",
    "DemoSourceMixin": "source",
    "TabletopDemos": "tabletop_dataset",
    "norm_stats_of": "tabletop_dataset",
    "write_demos": "tabletop_demos",
    "LeRobotDemos": "lerobot_format",
    "export_lerobot": "lerobot_export",
    "is_lerobot_dataset": "lerobot_format",
    "KEY_MAPS": "lerobot_format",
    "export_lerobot_v3": "lerobot_v3",
    "RecordedDemos": "recording",
    "record_episodes": "recording",
    "RingToy": "toy",
    "MnistGrids": "mnist",
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
