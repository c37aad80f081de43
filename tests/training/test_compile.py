"""``TrainerConfig.compile`` on a FlowVLA policy: the tensor-only submodules are compiled in
place, the tensordict plumbing (the instruction strings) stays eager, so a new batch's
instructions recompile nothing and the loss is the eager loss."""

from __future__ import annotations

import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.envs import suite_tasks
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.trainer import Trainer

INSTRUCTIONS = [s.instruction for s in suite_tasks("goal")]
SMALL = dict(d_model=32, depth=1, heads=2, mlp_dim=32, encoder_width=4, H=4)


def make(seed=0) -> FlowVLAPolicy:
    torch.manual_seed(seed)
    return FlowVLAPolicy(FlowVLAConfig(**SMALL, vocab=WordTokenizer.build_vocab(INSTRUCTIONS)))


def batch(first: int, B=4, seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    img = lambda: torch.randint(0, 256, (B, 3, 64, 64), dtype=torch.uint8, generator=g)  # noqa: E731
    return TensorDict(
        {
            "observation": {"image": img(), "wrist_image": img(), "state": torch.randn(B, 8)},
            "language_instruction": NonTensorStack(*INSTRUCTIONS[first : first + B]),
            "vla_action": {"chunk": torch.rand(B, 4, 4, generator=g) * 2 - 1},
            "action_is_pad": torch.zeros(B, 4, dtype=torch.bool),
        },
        [B],
    )


class Batches:
    def sample(self):
        return batch(0)


def test_compile_flag_compiles_the_tensor_modules_in_place_and_keeps_the_state_dict():
    policy = make()
    loss = policy.loss_module()
    keys = list(policy.state_dict())
    trainer = Trainer(
        loss,
        policy.parameters(),
        Batches(),
        TrainerConfig(steps=10, warmup_steps=1, compile=True),
        progress=False,
    )
    targets = policy.compile_targets()
    assert {id(m) for m in targets} == {
        id(policy.encoder.cameras["image"]),
        id(policy.encoder.cameras["wrist_image"]),
        id(policy.encoder.language),
        id(policy.encoder.state),
        id(policy.head),
    }
    assert all(m._compiled_call_impl is not None for m in targets)
    assert policy.encoder._compiled_call_impl is None  # the string plumbing stays eager
    assert trainer._forward is loss
    assert list(policy.state_dict()) == keys  # no "_orig_mod." prefixes in checkpoints
    plain = make()
    Trainer(
        plain.loss_module(), plain.parameters(), Batches(), TrainerConfig(steps=10, warmup_steps=1)
    )
    assert all(m._compiled_call_impl is None for m in plain.compile_targets())


@pytest.mark.slow
def test_compiled_loss_equals_eager_and_new_instructions_do_not_recompile():
    eager, compiled = make(), make()
    for module in compiled.compile_targets():
        module.compile()
    a, b = eager.loss_module(), compiled.loss_module()
    for i, first in enumerate((0, 4)):  # two batches with other instruction strings
        torch.manual_seed(i)
        want = a(batch(first, seed=i))["loss_flow"]
        torch.manual_seed(i)
        with torch._dynamo.config.patch(error_on_recompile=i > 0):
            got = b(batch(first, seed=i))["loss_flow"]
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
        got.backward()
    assert compiled.head.parameters().__next__().grad is not None
