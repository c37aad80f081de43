"""Training: the :class:`Trainer`, its config, batch sources and the recipes' scaffolding."""

from torchrl_flowvla.training.sources import EpochBatches, RandomBatches
from torchrl_flowvla.training.trainer import (
    CheckpointError,
    Trainer,
    TrainerConfig,
    load_checkpoint,
)

__all__ = [
    "CheckpointError",
    "EpochBatches",
    "RandomBatches",
    "Trainer",
    "TrainerConfig",
    "load_checkpoint",
]
