import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_flowvla.components import FlowMatchingLoss, MLPVelocityHead
from torchrl_flowvla.components.keys import FLOW_TIME, SAMPLE, VELOCITY

B, H, A = 6, 4, 5


class ElementwiseHead(nn.Module):
    """v = w * x_t + b * t, elementwise, so masked elements cannot leak into other elements."""

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.randn(H, A))
        self.b = nn.Parameter(torch.randn(H, A))

    def forward(self, x_t, t):
        return self.w * x_t + self.b * t.view(-1, 1, 1)


def draws(seed=0):
    """Fixed ``t`` ([B]) and ``x0`` ([B, H, A]) for a test, independent of the loss's draw order."""
    g = torch.Generator().manual_seed(100 + seed)
    return torch.rand(B, generator=g), torch.randn(B, H, A, generator=g)


def make_loss(seed=0, fixed=True, **kwargs):
    """The loss under test. With ``fixed``, its time and noise draws are :func:`draws`."""
    torch.manual_seed(seed)
    head = ElementwiseHead()
    velocity = TensorDictModule(head, in_keys=[SAMPLE, FLOW_TIME], out_keys=[VELOCITY])
    loss = FlowMatchingLoss(
        velocity, "uniform", generator=torch.Generator().manual_seed(seed), **kwargs
    )
    if fixed:
        t, x0 = draws(seed)
        loss.sample_time = lambda td: t
        loss.sample_noise = lambda x1: x0
    return loss


def batch(seed=1, pad=None):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({"action": torch.randn(B, H, A, generator=g)}, [B])
    if pad is not None:
        td["action_is_pad"] = pad
    return td


def manual_se(loss, td, seed=0):
    """Unmasked squared errors ``(v - (x1 - x0))^2`` at the draws of :func:`draws`."""
    t, x0 = draws(seed)
    v = loss.predict(td, t, x0)[VELOCITY]
    return (v - (td["action"] - x0)) ** 2


def test_loss_is_v_mse_and_reports_time_stats():
    loss = make_loss()
    td = batch()
    out = loss(td)
    assert torch.allclose(out["loss_flow"], manual_se(make_loss(), td).mean(), atol=1e-6)
    t, _ = draws()
    assert torch.allclose(out["flow_time_mean"], t.mean())
    assert out["flow_time_min"] >= 0 and out["flow_time_max"] <= 1
    out["loss_flow"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.parameters())


def test_loss_draws_from_its_generator():
    # the real draws: same generator seed -> same loss; the time stats match a fresh sampler
    td = batch()
    a, b = make_loss(fixed=False)(td), make_loss(fixed=False)(td)
    assert torch.equal(a["loss_flow"], b["loss_flow"])
    assert 0 <= a["flow_time_min"] <= a["flow_time_max"] <= 1


def test_loss_mask_excludes_padded_dims():
    mask = torch.tensor([True, True, False, True, False])
    td = batch()
    base = make_loss(loss_mask=mask)(td)["loss_flow"]
    perturbed = td.clone()
    perturbed["action"][..., ~mask] += 100.0
    assert torch.allclose(make_loss(loss_mask=mask)(perturbed)["loss_flow"], base)
    # ... but a supervised dim does change it
    moved = td.clone()
    moved["action"][..., 0] += 1.0
    assert not torch.allclose(make_loss(loss_mask=mask)(moved)["loss_flow"], base)
    se = manual_se(make_loss(), td)
    assert torch.allclose(base, se[..., mask].mean(), atol=1e-6)


def test_action_is_pad_excludes_padded_steps():
    pad = torch.zeros(B, H, dtype=torch.bool)
    pad[0, 2:] = True
    pad[3, 1:] = True
    td = batch(pad=pad)
    base = make_loss()(td)["loss_flow"]
    perturbed = td.clone()
    perturbed["action"][pad] += 100.0
    assert torch.allclose(make_loss()(perturbed)["loss_flow"], base)
    se = manual_se(make_loss(), td)
    assert torch.allclose(base, se[~pad].mean(), atol=1e-6)
    # disabling the pad key makes padded steps count again
    unmasked = make_loss(use_pad_mask=False)
    assert not torch.allclose(unmasked(perturbed)["loss_flow"], base)


def test_pad_and_dim_masks_combine():
    mask = torch.tensor([1, 1, 1, 0, 0])
    pad = torch.zeros(B, H, dtype=torch.bool)
    pad[:, -1] = True
    td = batch(pad=pad)
    got = make_loss(loss_mask=mask)(td)["loss_flow"]
    se = manual_se(make_loss(), td)
    assert torch.allclose(got, se[:, :-1, :3].mean(), atol=1e-6)


def test_set_keys_reads_canonical_vla_chunk():
    torch.manual_seed(0)
    head = MLPVelocityHead((H, A), hidden_dim=8, depth=1)
    velocity = TensorDictModule(head, in_keys=[("f", "xt"), "tau"], out_keys=[("f", "v")])
    loss = FlowMatchingLoss(velocity, "beta(0.5, 1)")
    loss.set_keys(
        target=("vla_action", "chunk"),
        pad_mask="is_pad",
        sample=("f", "xt"),
        time="tau",
        velocity=("f", "v"),
    )
    td = TensorDict(
        {
            "vla_action": {"chunk": torch.randn(B, H, A)},
            "is_pad": torch.zeros(B, H, dtype=torch.bool),
        },
        [B],
    )
    assert set(loss.in_keys) == {("vla_action", "chunk"), "is_pad"}
    assert torch.isfinite(loss(td)["loss_flow"])
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(bogus="x")


def test_pure_noise_schedule_trains_at_t_zero():
    torch.manual_seed(0)
    head = MLPVelocityHead((H, A), hidden_dim=8, depth=1)
    velocity = TensorDictModule(head, in_keys=[SAMPLE, FLOW_TIME], out_keys=[VELOCITY])
    out = FlowMatchingLoss(velocity, "pure_noise")(batch())
    assert out["flow_time_max"] == 0 and out["flow_time_std"] == 0


def test_reductions_and_bad_masks():
    td = batch()
    assert make_loss(reduction="none")(td)["loss_flow"].shape == (B, H, A)
    total = make_loss(reduction="sum")(td)["loss_flow"]
    assert torch.allclose(total, manual_se(make_loss(), td).sum(), rtol=1e-5)
    with pytest.raises(ValueError, match="reduction"):
        make_loss(reduction="max")
    with pytest.raises(ValueError, match="loss_mask has 3 entries"):
        make_loss(loss_mask=[True, False, True])(td)
    with pytest.raises(ValueError, match="not a prefix"):
        make_loss()(batch(pad=torch.zeros(B, H + 1, dtype=torch.bool)))


def test_same_seed_same_loss():
    td = batch()
    same = make_loss(3, fixed=False)(td)["loss_flow"], make_loss(3, fixed=False)(td)["loss_flow"]
    assert torch.equal(*same)
    assert not torch.equal(same[0], make_loss(4, fixed=False)(td)["loss_flow"])


def test_condition_encoder_parameters_are_trained():
    torch.manual_seed(0)
    enc = TensorDictModule(nn.Embedding(3, 4), in_keys=["c"], out_keys=["condition"])
    head = MLPVelocityHead(2, condition_dim=4, hidden_dim=8, depth=1)
    velocity = TensorDictModule(head, in_keys=[SAMPLE, FLOW_TIME, "condition"], out_keys=[VELOCITY])
    loss = FlowMatchingLoss(velocity, condition_encoder=enc)
    before = enc.module.weight.detach().clone()
    opt = torch.optim.SGD(loss.parameters(), lr=0.1)
    td = TensorDict({"c": torch.tensor([0, 1, 2, 0]), "action": torch.randn(4, 2)}, [4])
    loss(td)["loss_flow"].backward()
    opt.step()
    assert not torch.equal(before, enc.module.weight)  # the caller's modules are the ones trained
