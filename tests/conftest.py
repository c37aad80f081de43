import pytest
import torch

#: the served-policy tests' small policy: 32x32 images, H=6, 8 padded action dims
SERVED = {"image_size": 32, "H": 6, "model_action_dim": 8}


@pytest.fixture(scope="module")
def served_policy():
    """A small untrained FlowVLAPolicy on the goal suite's vocabulary (:data:`SERVED`)."""
    from torchrl_flowvla.components.encoders import WordTokenizer
    from torchrl_flowvla.envs import suite_tasks
    from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy

    torch.manual_seed(0)
    vocab = WordTokenizer.build_vocab([s.instruction for s in suite_tasks("goal")])
    cfg = FlowVLAConfig(
        d_model=32, depth=2, heads=2, mlp_dim=64, encoder_width=8, vocab=vocab, **SERVED
    )
    return FlowVLAPolicy(cfg)
