"""``TrainerConfig.fused_optimizer`` and ``amp="bf16"`` on a FlowVLA policy: the fused AdamW
is built and checked, and a bf16 step runs the convolutions in bf16 (from a bf16 image) and
the action head's attention written out, its softmax in fp32 (CPU flash attention's bf16
backward is about 9x its fp32 one), while every forward outside a step, the EMA's inference
weights included, stays fp32."""

from __future__ import annotations

import pytest
import torch
from test_compile import Batches, make

from torchrl_flowvla.components import heads
from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.trainer import Trainer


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


def test_a_bf16_step_writes_the_head_attention_out(monkeypatch):
    policy = make()
    seen = {"conv": [], "attention": [], "written_out": 0}
    policy.encoder.cameras["image"].features[0].register_forward_hook(
        lambda m, i, o: seen["conv"].append((i[0].dtype, o.dtype))
    )
    attention = heads._attention

    def spy(q, k, v, mask, p):
        out = attention(q, k, v, mask, p)
        seen["attention"].append((q.dtype, out.dtype))
        return out

    monkeypatch.setattr(heads, "_attention", spy)
    written_out = heads._cpu_autocast_attention

    def count(*args):
        seen["written_out"] += 1
        return written_out(*args)

    monkeypatch.setattr(heads, "_cpu_autocast_attention", count)
    cfg = TrainerConfig(steps=2, warmup_steps=1, amp="bf16", fused_optimizer=True)
    trainer = Trainer(
        policy.loss_module(), policy.parameters(), Batches(), cfg, model=policy, progress=False
    )
    trainer.fit()
    assert set(seen["conv"]) == {(torch.bfloat16, torch.bfloat16)}
    # the head's q, k, v come from bf16 linears; every call is the written-out attention
    assert seen["attention"] and set(seen["attention"]) == {(torch.bfloat16, torch.bfloat16)}
    assert seen["written_out"] == len(seen["attention"])
    assert all(h["loss"] == h["loss"] for h in trainer.history)  # finite, no NaN
    seen["conv"].clear()
    with torch.no_grad():
        trainer.inference_model().loss_module()(Batches().sample())
        policy.loss_module()(Batches().sample())
    assert set(seen["conv"]) == {(torch.float32, torch.float32)}
