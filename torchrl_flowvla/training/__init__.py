"""Training: the :class:`Trainer`, its config, batch sources, checkpoints and what a result records."""

from torchrl_flowvla.training.checkpoint import CheckpointError, load_checkpoint
from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.sources import EpochBatches, RandomBatches
from torchrl_flowvla.training.trainer import Trainer

__all__ = [
    "CheckpointError",
    "EpochBatches",
    "RandomBatches",
    "Trainer",
    "TrainerConfig",
    "load_checkpoint",
]
