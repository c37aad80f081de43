import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_flowvla.components import EulerSampler, LinearPath, check_flow_steps
from torchrl_flowvla.components.keys import (
    CONDITION,
    FLOW_TIME,
    NOISE,
    SAMPLE,
    TRAJECTORY,
    VELOCITY,
)


class Field(nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, x, t):
        return self.fn(x, t)


def velocity_module(fn):
    return TensorDictModule(Field(fn), in_keys=[SAMPLE, FLOW_TIME], out_keys=[VELOCITY])


def test_linear_path_identities():
    g = torch.Generator().manual_seed(0)
    x0, x1 = torch.randn(5, 3, 2, generator=g), torch.randn(5, 3, 2, generator=g)
    t = torch.rand(5, generator=g)
    path = LinearPath()
    x_t = path.interpolate(x0, x1, t)
    assert torch.allclose(path.interpolate(x0, x1, torch.zeros(5)), x0)
    assert torch.allclose(path.interpolate(x0, x1, torch.ones(5)), x1)
    v = path.target_velocity(x0, x1)
    # with the true conditional velocity, x1_hat recovers x1 at every t
    assert torch.allclose(path.x1_hat(x_t, v, t), x1, atol=1e-6)
    assert torch.allclose(path.x0_hat(x_t, v, t), x0, atol=1e-6)


@pytest.mark.parametrize("fs", [1, 2, 7, 10])
def test_euler_exact_for_constant_field(fs):
    c = torch.tensor([1.5, -2.0])
    sampler = EulerSampler(velocity_module(lambda x, t: c.expand_as(x)), (2,), fs=fs)
    x0 = torch.randn(8, 2, generator=torch.Generator().manual_seed(1))
    out = sampler(TensorDict({NOISE: x0}, [8]))
    assert torch.allclose(out["action"], x0 + c, atol=1e-6)


def test_euler_first_order_for_linear_field():
    a = 0.8
    x0 = torch.randn(4, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    sampler = EulerSampler(velocity_module(lambda x, t: a * x), (3,), dtype=torch.float64)
    errors = {}
    for fs in (1, 4, 16, 64, 256):
        x1 = sampler(TensorDict({NOISE: x0}, [4]), fs=fs)["action"]
        # explicit Euler on dx/dt = a x is x0 (1 + a/fs)^fs
        assert torch.allclose(x1, x0 * (1 + a / fs) ** fs)
        errors[fs] = (x1 - x0 * math.exp(a)).abs().max().item()
    for fs in (16, 64):
        ratio = errors[fs] / errors[4 * fs]
        assert 3.7 < ratio < 4.3  # error ~ C / fs: first order


def test_euler_time_grid_runs_from_noise_to_data():
    seen = []

    def fn(x, t):
        seen.append(t[0].item())
        return torch.ones_like(x) * t.unsqueeze(-1)

    sampler = EulerSampler(velocity_module(fn), (1,), fs=4, return_trajectory=True)
    out = sampler(TensorDict({NOISE: torch.zeros(2, 1)}, [2]))
    assert seen == [0.0, 0.25, 0.5, 0.75]  # left endpoints k/fs, starting at noise t=0
    assert torch.allclose(out["action"], torch.full((2, 1), sum(seen) / 4))
    traj = out[TRAJECTORY]
    assert traj.shape == (2, 5, 1)
    assert torch.equal(traj[:, 0], torch.zeros(2, 1)) and torch.equal(traj[:, -1], out["action"])


def test_condition_computed_once_and_reused():
    calls = []

    class Encoder(nn.Module):
        def forward(self, label):
            calls.append(1)
            return label.float().unsqueeze(-1)

    encoder = TensorDictModule(Encoder(), in_keys=["label"], out_keys=[CONDITION])

    class Head(nn.Module):
        def forward(self, x, t, c):
            return c.expand_as(x)

    velocity = TensorDictModule(Head(), in_keys=[SAMPLE, FLOW_TIME, CONDITION], out_keys=[VELOCITY])
    sampler = EulerSampler(velocity, (3,), condition_encoder=encoder, fs=10)
    assert sampler.in_keys == ["label"]
    td = TensorDict({"label": torch.tensor([0, 1, 2])}, [3])
    x0 = torch.zeros(3, 3)
    td.set(NOISE, x0)
    out = sampler(td)
    assert len(calls) == 1
    assert torch.allclose(out["action"], torch.tensor([0.0, 1.0, 2.0]).unsqueeze(-1).expand(3, 3))
    # no flow internals leak into the caller's tensordict
    assert SAMPLE not in out.keys(True) and CONDITION not in out.keys()


def test_euler_reproducible_with_generator_and_fs_override():
    sampler = EulerSampler(velocity_module(lambda x, t: -x), (2,), fs=3)
    td = TensorDict({}, [5])
    a = sampler(td.clone(), generator=torch.Generator().manual_seed(7))["action"]
    b = sampler(td.clone(), generator=torch.Generator().manual_seed(7))["action"]
    assert torch.equal(a, b)
    c = sampler(td.clone(), fs=1, generator=torch.Generator().manual_seed(7))["action"]
    assert torch.allclose(c, torch.zeros_like(c))  # x0 + (-x0) * 1


@pytest.mark.parametrize("bad", [0, -3, 1.5, "2", True, None])
def test_invalid_flow_steps(bad):
    with pytest.raises(ValueError, match=f"fs={bad!r}"):
        check_flow_steps(bad)
    sampler = EulerSampler(velocity_module(lambda x, t: x), (2,))
    if bad is not None:  # None means "use the default" at call time
        with pytest.raises(ValueError, match="fs"):
            sampler(TensorDict({}, [1]), fs=bad)
        with pytest.raises(ValueError, match="fs"):
            EulerSampler(velocity_module(lambda x, t: x), (2,), fs=bad)


def test_wrong_noise_shape_is_reported():
    sampler = EulerSampler(velocity_module(lambda x, t: x), (2,))
    with pytest.raises(ValueError, match="expected"):
        sampler(TensorDict({NOISE: torch.zeros(3, 5)}, [3]))


# ------------------------------------------------------------------ decoding temperature
def _mlp_field():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 16), nn.Tanh(), nn.Linear(16, 2))
    return velocity_module(lambda x, t: net(torch.cat([x, t[..., None]], -1)))


def test_noise_scale_zero_is_one_deterministic_chunk_for_any_generator():
    sampler = EulerSampler(_mlp_field(), (2,), fs=10)
    td = TensorDict({}, [4])
    outs = [
        sampler(td.clone(), generator=torch.Generator().manual_seed(s), noise_scale=0.0)["action"]
        for s in (1, 2, 3)
    ]
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])
    assert torch.equal(outs[0][0], outs[0][3])  # every row decodes from x0 = 0
    with_noise = sampler(TensorDict({NOISE: torch.randn(4, 2)}, [4]), noise_scale=0.0)["action"]
    assert torch.equal(with_noise, outs[0])  # a given x0 is scaled too


@pytest.mark.parametrize("scale", [0.0, 0.5, 2.0])
def test_one_step_at_scale_s_is_s_x0_plus_the_velocity_there(scale):
    field = _mlp_field()
    sampler = EulerSampler(field, (2,), fs=1)
    x0 = torch.randn(5, 2, generator=torch.Generator().manual_seed(4))
    out = sampler(TensorDict({NOISE: x0}, [5]), noise_scale=scale)["action"]
    start = scale * x0
    v = field(TensorDict({SAMPLE: start, FLOW_TIME: torch.zeros(5)}, [5]))[VELOCITY]
    torch.testing.assert_close(out, start + v, rtol=0, atol=0)
    # the constructor's default and the call's override agree
    made = EulerSampler(field, (2,), fs=1, noise_scale=scale)
    assert torch.equal(made(TensorDict({NOISE: x0}, [5]))["action"], out)


def test_the_default_path_is_the_unscaled_euler_loop_bit_for_bit():
    field = _mlp_field()
    sampler = EulerSampler(field, (2,), fs=4)
    x0 = torch.randn(6, 2, generator=torch.Generator().manual_seed(9))
    x = x0.clone()  # the loop as written before the temperature existed: no multiplication
    for k in range(4):
        t = torch.full((6,), k * 0.25)
        x = x + 0.25 * field(TensorDict({SAMPLE: x, FLOW_TIME: t}, [6]))[VELOCITY]
    for kwargs in ({}, {"noise_scale": 1.0}, {"noise_scale": 1}):
        assert torch.equal(sampler(TensorDict({NOISE: x0}, [6]), **kwargs)["action"], x)
    drawn = sampler(TensorDict({}, [6]), generator=torch.Generator().manual_seed(2))["action"]
    again = sampler(
        TensorDict({NOISE: torch.randn(6, 2, generator=torch.Generator().manual_seed(2))}, [6])
    )
    assert torch.equal(drawn, again["action"])


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "1", True, None])
def test_a_bad_noise_scale_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="noise_scale must be a"):
        EulerSampler(velocity_module(lambda x, t: x), (2,), noise_scale=bad)
    if bad is not None:  # None at call time: the sampler's own
        with pytest.raises(ValueError, match="noise_scale must be a"):
            EulerSampler(velocity_module(lambda x, t: x), (2,))(
                TensorDict({}, [1]), noise_scale=bad
            )
