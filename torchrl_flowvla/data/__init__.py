"""torchrl_flowvla.data."""
