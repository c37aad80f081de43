"""torchrl_flowvla.evaluation."""
