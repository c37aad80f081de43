"""torchrl_flowvla.training."""
