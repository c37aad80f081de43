"""``TrainerConfig.amp="bf16_encoders"`` and ``fused_optimizer``: the camera encoders run in
bf16 during training only (the EMA's inference weights and any forward outside a step stay
fp32), the state dict is unchanged, and a loss that names no modules is refused."""

from __future__ import annotations

import pytest
import torch
from test_compile import Batches, make
from torch import nn

from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.precision import ModuleAutocast
from torchrl_flowvla.training.trainer import Trainer


def _dtypes(policy) -> dict:
    """Records the dtype of each camera encoder's first conv output and its own output."""
    seen = {"conv": [], "out": []}
    for cam in policy.encoder.cameras.values():
        cam.features[0].register_forward_hook(lambda m, i, o: seen["conv"].append(o.dtype))
        cam.register_forward_hook(lambda m, i, o: seen["out"].append(o.dtype))
    return seen


def test_bf16_encoders_runs_the_cameras_in_bf16_in_a_step_and_fp32_outside():
    policy = make()
    keys = list(policy.state_dict())
    cfg = TrainerConfig(steps=3, warmup_steps=1, amp="bf16_encoders", ema_decay=0.9)
    trainer = Trainer(
        policy.loss_module(), policy.parameters(), Batches(), cfg, model=policy, progress=False
    )
    seen = _dtypes(policy)
    trainer.fit()
    # inside a step: each camera's convolutions in bf16, its tokens back in fp32
    assert seen["conv"] and set(seen["conv"]) == {torch.bfloat16}
    assert set(seen["out"]) == {torch.float32}
    assert list(policy.state_dict()) == keys
    assert all(math_ok(h["loss"]) for h in trainer.history)
    # outside a step (a held-out loss, a query) and in the EMA's inference weights: fp32
    seen["conv"].clear()
    with torch.no_grad():
        policy.loss_module()(Batches().sample())
    assert set(seen["conv"]) == {torch.float32}
    ema = trainer.inference_model()
    ema_seen = _dtypes(ema)
    with torch.no_grad():
        ema.loss_module()(Batches().sample())
    assert set(ema_seen["conv"]) == {torch.float32}


def math_ok(value: float) -> bool:
    return value == value and abs(value) != float("inf")


def test_bf16_encoders_refuses_a_loss_that_names_no_modules():
    class Plain(nn.Module):
        def forward(self, td):
            return {"loss": td["x"].sum()}

    with pytest.raises(ValueError, match="bf16_encoders.*Plain names none"):
        Trainer(
            Plain(),
            [nn.Parameter(torch.zeros(1))],
            Batches(),
            TrainerConfig(steps=2, warmup_steps=1, amp="bf16_encoders"),
        )


def test_fused_optimizer_is_adamw_fused_and_checked():
    policy = make()
    cfg = TrainerConfig(steps=2, warmup_steps=1, fused_optimizer=True)
    trainer = Trainer(policy.loss_module(), policy.parameters(), Batches(), cfg, progress=False)
    assert trainer.optimizer.defaults["fused"] is True
    plain = Trainer(
        policy.loss_module(),
        policy.parameters(),
        Batches(),
        TrainerConfig(steps=2, warmup_steps=1),
        progress=False,
    )
    assert not plain.optimizer.defaults["fused"]
    with pytest.raises(ValueError, match="fused_optimizer must be true or false, got 'yes'"):
        TrainerConfig(steps=2, warmup_steps=1, fused_optimizer="yes")


def test_module_autocast_closes_a_context_its_module_left_open():
    class Boom(nn.Module):
        def forward(self, x):
            raise RuntimeError("boom")

    boom = Boom()
    autocast = ModuleAutocast([boom], "cpu")
    with pytest.raises(RuntimeError, match="boom"), autocast:
        boom(torch.ones(1))
    assert not torch.is_autocast_enabled("cpu")
    assert autocast._open == []
    with pytest.raises(ValueError, match="at least one module"):
        ModuleAutocast([], "cpu")
