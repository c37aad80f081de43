import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_flowvla.components import (
    FlowMatchingLoss,
    gaussian_mixture_velocity_loss,
    mixture_trace_variance,
    mixture_velocity_variance,
    velocity_profile,
)
from torchrl_flowvla.components.keys import FLOW_TIME, SAMPLE, VELOCITY
from torchrl_flowvla.data.toy import RingToy

STD = 0.5


@pytest.mark.parametrize("condition", ["none", "group", "mode"])
def test_oracle_at_t0_is_trace_variance(condition):
    toy = RingToy(condition, radius=4.0, std=STD)
    per_c = gaussian_mixture_velocity_loss(
        [0.0], toy.means, STD, toy.weights, per_condition=True, n_mc=16
    )
    assert torch.equal(per_c[:, 0], mixture_trace_variance(toy.means, STD, toy.weights))
    # and Tr Var(x1 | c) from a large sample agrees with the closed form
    td = toy.sample(200_000, generator=torch.Generator().manual_seed(0))
    x, c = td["action"].double(), td["condition_id"]
    empirical = torch.stack([x[c == i].var(0).sum() for i in range(toy.n_conditions)])
    assert torch.allclose(empirical, per_c[:, 0], rtol=0.02)


def test_ring_values_by_hand():
    # no condition: d s^2 + r^2; exact mode: d s^2; t=1: d for every condition
    for condition, expected in [("none", 2 * STD**2 + 16.0), ("mode", 2 * STD**2)]:
        toy = RingToy(condition, radius=4.0, std=STD)
        rv = gaussian_mixture_velocity_loss(
            [0.0, 1.0], toy.means, STD, toy.weights, condition_probs=toy.condition_probs, n_mc=512
        )
        assert rv[0].item() == pytest.approx(expected, rel=1e-12)
        assert rv[1].item() == pytest.approx(2.0, rel=1e-9)


def test_single_gaussian_closed_form():
    means = torch.tensor([[1.0, -2.0, 0.5]])
    t = torch.tensor([0.0, 0.2, 0.5, 0.8, 1.0], dtype=torch.float64)
    rv = gaussian_mixture_velocity_loss(t, means, STD, torch.ones(1), n_mc=64)
    assert torch.allclose(rv, 3 * STD**2 / (t**2 * STD**2 + (1 - t) ** 2))


def brute_force_velocity_variance(x_t, t, toy, n_prior, generator):
    """Tr Var(x1 - x0 | x_t) by self-normalised importance sampling from the prior of x1."""
    prior = toy.sample(n_prior, generator=generator)["action"].double()  # [P, d]
    logw = -((x_t.unsqueeze(1) - t * prior) ** 2).sum(-1) / (2 * (1 - t) ** 2)  # [M, P]
    w = torch.softmax(logw, dim=-1)
    mean = w @ prior
    second = w @ (prior**2)
    return (second - mean**2).sum(-1) / (1 - t) ** 2


@pytest.mark.parametrize("t", [0.25, 0.5, 0.7])
def test_closed_form_agrees_with_brute_force(t):
    g = torch.Generator().manual_seed(1)
    toy = RingToy("none", radius=4.0, std=STD)
    x1 = toy.sample(200, generator=g)["action"].double()
    x_t = t * x1 + (1 - t) * torch.randn(x1.shape, generator=g, dtype=torch.float64)
    closed = mixture_velocity_variance(x_t, t, toy.means, STD, toy.weights[0])
    brute = brute_force_velocity_variance(x_t, t, toy, 50_000, g)
    assert torch.allclose(closed.mean(), brute.mean(), rtol=0.03)
    assert (closed - brute).abs().median() < 0.05 * closed.mean()
    # and the Monte Carlo average of the oracle matches the brute force average over x_t
    oracle = gaussian_mixture_velocity_loss(
        [t], toy.means, STD, toy.weights, n_mc=20_000, generator=g
    )
    x1b = toy.sample(1000, generator=g)["action"].double()
    x_tb = t * x1b + (1 - t) * torch.randn(x1b.shape, generator=g, dtype=torch.float64)
    brute_avg = brute_force_velocity_variance(x_tb, t, toy, 20_000, g).mean()
    assert oracle.item() == pytest.approx(brute_avg.item(), rel=0.05)


def test_oracle_rejects_bad_input():
    means = torch.zeros(2, 2)
    with pytest.raises(ValueError, match="std"):
        gaussian_mixture_velocity_loss([0.5], means, 0.0, torch.tensor([0.5, 0.5]))
    with pytest.raises(ValueError, match="sum to 1"):
        gaussian_mixture_velocity_loss([0.5], means, 1.0, torch.tensor([0.5, 0.6]))
    with pytest.raises(ValueError, match="inside"):
        gaussian_mixture_velocity_loss([1.5], means, 1.0, torch.tensor([0.5, 0.5]))
    with pytest.raises(ValueError, match="n_mc"):
        gaussian_mixture_velocity_loss([0.5], means, 1.0, torch.tensor([0.5, 0.5]), n_mc=0)


class OptimalGaussianVelocity(nn.Module):
    """E[x1 - x0 | x_t] for x1 ~ N(mu, s^2 I): the Bayes-optimal velocity."""

    def __init__(self, mu, s):
        super().__init__()
        self.mu, self.s2 = mu, s * s

    def forward(self, x_t, t):
        t = t.unsqueeze(-1)
        var_t = t**2 * self.s2 + (1 - t) ** 2
        x1_mean = self.mu + (t * self.s2 / var_t) * (x_t - t * self.mu)
        return (x1_mean - x_t) / (1 - t)


def test_velocity_profile_of_bayes_optimal_field_is_the_oracle():
    mu = torch.tensor([2.0, -1.0])
    velocity = TensorDictModule(
        OptimalGaussianVelocity(mu, STD), in_keys=[SAMPLE, FLOW_TIME], out_keys=[VELOCITY]
    )
    loss = FlowMatchingLoss(velocity)
    g = torch.Generator().manual_seed(0)
    data = TensorDict({"action": mu + STD * torch.randn(20_000, 2, generator=g)}, [20_000])
    t_grid = [0.0, 0.3, 0.6, 0.9]
    prof = velocity_profile(loss, data, t_grid, generator=g, batch_size=4096)
    oracle = gaussian_mixture_velocity_loss(t_grid, mu[None], STD, torch.ones(1)).float()
    assert prof["v_mse"].shape == (4,)
    assert ((prof["v_mse"] - oracle).abs() < 4 * prof["sem"]).all()
    # a sub-optimal field sits above the oracle
    worse = TensorDictModule(
        OptimalGaussianVelocity(mu + 1.0, STD), in_keys=[SAMPLE, FLOW_TIME], out_keys=[VELOCITY]
    )
    prof_worse = velocity_profile(FlowMatchingLoss(worse), data, t_grid, generator=g)
    assert (prof_worse["v_mse"] > 1.1 * oracle).all()


def test_velocity_profile_rejects_bad_grid():
    velocity = TensorDictModule(nn.Identity(), in_keys=[SAMPLE], out_keys=[VELOCITY])
    data = TensorDict({"action": torch.zeros(4, 2)}, [4])
    with pytest.raises(ValueError, match="t_grid"):
        velocity_profile(FlowMatchingLoss(velocity), data, [0.5, 1.2])
    # identity velocity on zero data: v = x_t = 0.5 x0 against target -x0, error 2.25 |x0|^2
    g = torch.Generator().manual_seed(0)
    out = velocity_profile(FlowMatchingLoss(velocity), data, [0.5], generator=g)
    x0 = torch.randn(4, 2, generator=torch.Generator().manual_seed(0))
    assert out["v_mse"].item() == pytest.approx(2.25 * x0.pow(2).sum(-1).mean().item(), rel=1e-5)
