"""torchrl_flowvla.envs."""
