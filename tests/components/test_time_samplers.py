import math
import re

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from scipy import stats
from tensordict import TensorDict

from torchrl_flowvla.components import (
    BetaTime,
    ShiftedTime,
    from_openpi_time,
    make_time_sampler,
    to_openpi_time,
)

N = 20_000


def draw(spec, n=N, seed=0):
    g = torch.Generator().manual_seed(seed)
    return make_time_sampler(spec).sample((n,), generator=g, dtype=torch.float64).numpy()


def shift_u(t, alpha):  # inverse of t = u / (1 + (alpha-1)(1-u))
    return alpha * t / (1 + (alpha - 1) * t)


CASES = {
    "uniform": stats.uniform.cdf,
    "beta(0.5, 1.0)": stats.beta(0.5, 1.0).cdf,
    "beta(2, 5)": stats.beta(2, 5).cdf,
    "shift(3)": lambda t: shift_u(t, 3.0),
    "shift(4, beta(1, 1.5))": lambda t: stats.beta(1, 1.5).cdf(shift_u(t, 4.0)),
    "shift(0.5, logit_normal(0.2, 0.7))": lambda t: stats.norm(0.2, 0.7).cdf(
        stats.logistic.ppf(shift_u(t, 0.5))
    ),
    "logit_normal(0.5, 0.8)": lambda t: stats.norm(0.5, 0.8).cdf(stats.logistic.ppf(t)),
    "openpi(beta(1.5, 1), 1, 0)": stats.beta(1, 1.5).cdf,
    # OpenPI's exact default: t_op = 0.001 + 0.999 u, u ~ Beta(1.5, 1); t = 1 - t_op
    "openpi()": lambda t: 1 - stats.beta(1.5, 1).cdf(np.clip((1 - t - 0.001) / 0.999, 0, 1)),
}


@pytest.mark.parametrize("spec", list(CASES))
def test_sampler_matches_analytic_cdf(spec):
    samples = draw(spec)
    assert samples.min() >= 0 and samples.max() <= 1
    assert stats.kstest(samples, CASES[spec]).pvalue > 0.01


def test_ks_check_can_fail():
    # The same KS check rejects a sampler that does not follow the claimed law.
    assert stats.kstest(draw("beta(0.5, 1.0)"), stats.uniform.cdf).pvalue < 1e-6
    assert stats.kstest(draw("shift(3)"), CASES["shift(4, beta(1, 1.5))"]).pvalue < 1e-6


@pytest.mark.parametrize(
    "spec",
    [
        "uniform",
        "shift(3)",
        "logit_normal(0.5, 0.8)",
        "openpi(logit_normal(0, 1), 1, 0)",
        "openpi(logit_normal(0, 1))",
    ],
)
def test_closed_form_cdf_matches_reference(spec):
    t = torch.linspace(0.01, 0.99, 50, dtype=torch.float64)
    ref = {
        "openpi(logit_normal(0, 1), 1, 0)": lambda t: 1 - stats.norm.cdf(stats.logistic.ppf(1 - t)),
        "openpi(logit_normal(0, 1))": lambda t: (
            1
            - stats.norm.cdf(stats.logistic.ppf(np.clip((1 - t - 0.001) / 0.999, 1e-12, 1 - 1e-12)))
        ),
    }.get(spec, CASES.get(spec))
    got = make_time_sampler(spec).cdf(t).numpy()
    assert got == pytest.approx(ref(t.numpy()), abs=1e-6)


@pytest.mark.parametrize(
    "spec",
    [
        "uniform",
        "beta(0.5, 1.0)",
        "beta(2, 5)",
        "shift(4, beta(1, 1.5))",
        "logit_normal(0, 1)",
        "openpi(beta(1.5, 1), 1, 0)",
        "openpi()",
    ],
)
def test_density_integrates_to_one_and_matches_histogram(spec):
    sampler = make_time_sampler(spec)
    # grid clustered quadratically at both ends, so integrable singularities are resolved
    u = torch.linspace(0, 1, 200_001, dtype=torch.float64)[1:-1]
    t = (1 - torch.cos(math.pi * u)) / 2
    p = sampler.density(t)
    assert torch.trapezoid(p, t).item() == pytest.approx(1.0, abs=2e-3)
    # density against an empirical histogram away from singular endpoints
    samples = torch.as_tensor(draw(spec, n=200_000))
    edges = torch.linspace(0.1, 0.9, 9, dtype=torch.float64)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        frac = ((samples >= lo) & (samples < hi)).double().mean().item()
        mid = torch.linspace(lo.item(), hi.item(), 101, dtype=torch.float64)
        mass = torch.trapezoid(sampler.density(mid), mid).item()
        assert frac == pytest.approx(mass, abs=4e-3)


def test_beta_density_known_value():
    # Beta(2, 5) density at 0.2: 30 * 0.2 * 0.8^4
    assert BetaTime(2, 5).density(torch.tensor([0.2], dtype=torch.float64)).item() == pytest.approx(
        30 * 0.2 * 0.8**4
    )


def test_pure_noise_is_zero_without_density():
    s = make_time_sampler("pure_noise")
    assert (s.sample((100,)) == 0).all()
    assert not s.has_density
    with pytest.raises(NotImplementedError):
        s.density(torch.tensor([0.5]))


def test_shift_alpha_one_is_base():
    for base in ["uniform", "beta(0.5, 1.0)", "logit_normal(0.3, 1.2)"]:
        a = make_time_sampler(base).sample((1000,), generator=torch.Generator().manual_seed(3))
        b = ShiftedTime(1.0, base).sample((1000,), generator=torch.Generator().manual_seed(3))
        assert torch.equal(a, b)


def test_larger_alpha_moves_mass_to_noise():
    t = torch.linspace(0.05, 0.95, 19, dtype=torch.float64)
    cdfs = [ShiftedTime(a).cdf(t) for a in (1.0, 2.0, 4.0, 8.0)]
    for lo, hi in zip(cdfs[:-1], cdfs[1:], strict=True):
        assert (hi > lo).all()  # first-order stochastic dominance toward t=0
    means = [float(draw(f"shift({a}, beta(1, 1.5))").mean()) for a in (1, 2, 4, 8)]
    assert means == sorted(means, reverse=True)
    assert means[-1] < 0.5 * means[0]


def test_openpi_conversion_round_trips():
    t = torch.rand(1000, dtype=torch.float64)
    assert torch.equal(from_openpi_time(to_openpi_time(t)), t)
    assert torch.allclose(to_openpi_time(from_openpi_time(t)), t)
    assert to_openpi_time(torch.tensor(0.0)) == 1.0  # paper noise endpoint is OpenPI's t_op=1
    # OpenPI's Beta(1.5, 1) in its coordinate, unsqueezed, has the law of Beta(1, 1.5) in ours
    s = make_time_sampler("openpi(beta(1.5, 1), 1, 0)")
    grid = torch.linspace(0.01, 0.99, 21, dtype=torch.float64)
    assert torch.allclose(s.density(grid), BetaTime(1, 1.5).density(grid), atol=1e-9)


def test_openpi_default_is_openpis_squeezed_draw():
    # OpenPI draws t_op = Beta(1.5, 1) * 0.999 + 0.001, so t = 1 - t_op never exceeds 0.999
    default = make_time_sampler("openpi()")
    assert default.spec == make_time_sampler("openpi(beta(1.5, 1))").spec
    assert default.spec == "openpi(beta(1.5, 1.0), 0.999, 0.001)"
    assert make_time_sampler(default.spec).spec == default.spec
    assert make_time_sampler(default.to_config()).spec == default.spec
    g = torch.Generator().manual_seed(0)
    t = default.sample((1_000_000,), generator=g, dtype=torch.float64)
    assert t.max().item() <= 0.999 + 1e-12 and t.min().item() >= 0
    # the unsqueezed form does reach past 0.999 (about 31 in 1e6 draws)
    raw = make_time_sampler("openpi(beta(1.5, 1), 1, 0)").sample(
        (1_000_000,), generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    assert (raw > 0.999).sum().item() > 5
    with pytest.raises(ValueError, match="offset \\+ scale <= 1"):
        make_time_sampler("openpi(uniform, 0.999, 0.01)")


@pytest.mark.parametrize(
    "config",
    [
        "shift(4, beta(1, 1.5))",
        {"name": "shift", "alpha": 4, "base": {"name": "beta", "a": 1, "b": 1.5}},
        OmegaConf.create({"name": "shift", "alpha": 4, "base": "beta(1, 1.5)"}),
        "shift(alpha=4, base=beta(1, 1.5))",
    ],
)
def test_factory_accepts_strings_and_mappings(config):
    s = make_time_sampler(config)
    assert s.spec == "shift(4.0, beta(1.0, 1.5))"
    assert make_time_sampler(s.spec).spec == s.spec
    assert make_time_sampler(s.to_config()).spec == s.spec


def test_forward_writes_flow_time_and_is_reproducible():
    s = make_time_sampler("beta(0.5, 1.0)")
    td = TensorDict({}, batch_size=[4, 3])
    a = s(td.clone(), generator=torch.Generator().manual_seed(1))["flow_time"]
    b = s(td.clone(), generator=torch.Generator().manual_seed(1))["flow_time"]
    assert a.shape == (4, 3) and torch.equal(a, b)
    s2 = make_time_sampler("uniform", out_key=("flow", "t"))
    assert s2(td.clone())["flow", "t"].shape == (4, 3)


@pytest.mark.parametrize(
    "spec, needle",
    [
        ("shift(0)", "alpha=0"),
        ("shift(-1.5)", "alpha=-1.5"),
        ({"name": "shift", "alpha": 0.0}, "alpha=0.0"),
        ("beta(0, 1)", "a=0"),
        ("beta(1, -2)", "b=-2"),
        ("logit_normal(0, 0)", "s=0"),
        ("beta(nan, 1)", "a"),
        ("cosine", "'cosine'"),
        ({"name": "warp"}, "'warp'"),
        ("shift(4, bogus)", "'bogus'"),
        ("beta(1, 2, 3)", "at most 2"),
        ({"name": "beta", "a": 1, "b": 1, "c": 2}, "'c'"),
        ("beta(1,", "cannot parse"),
    ],
)
def test_invalid_parameters_name_the_value(spec, needle):
    with pytest.raises(ValueError, match=re.escape(needle)):
        make_time_sampler(spec)


def test_unknown_name_lists_known():
    with pytest.raises(ValueError) as err:
        make_time_sampler("cosine")
    assert "uniform" in str(err.value) and "shift" in str(err.value)


def test_density_of_shift_is_jacobian_correct():
    s = ShiftedTime(3.0)
    t = torch.tensor([0.3], dtype=torch.float64)
    h = 1e-6
    numeric = (s.cdf(t + h) - s.cdf(t - h)) / (2 * h)
    assert s.density(t).item() == pytest.approx(numeric.item(), rel=1e-5)
    # at t = 0 the Jacobian is alpha and the uniform base density is 1
    assert s.density(torch.tensor([0.0], dtype=torch.float64)).item() == pytest.approx(3.0)


@pytest.mark.parametrize(
    "spec, needle",
    [
        ("shift(True)", "shift: alpha must be a number, not a boolean, got alpha=True"),
        ("beta(1, False)", "beta: b must be a number, not a boolean, got b=False"),
        ("logit_normal(m=True)", "logit_normal: m must be a number, not a boolean, got m=True"),
    ],
)
def test_a_boolean_argument_is_named(spec, needle):
    """A boolean in a spec string is refused by the sampler's own check, which names the
    argument (the parser used to refuse it without saying which one)."""
    with pytest.raises(TypeError, match=re.escape(needle)):
        make_time_sampler(spec)
