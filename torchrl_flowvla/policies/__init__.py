"""torchrl_flowvla.policies."""
