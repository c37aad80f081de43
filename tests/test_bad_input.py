"""Bad input to the public components: each case gets a clear error naming the value, or behaves
correctly (the NaN-in-a-masked-target case). One test per case of the hardening issue."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_flowvla.components import (
    EulerSampler,
    FlowMatchingLoss,
    LinearPath,
    MLPVelocityHead,
    make_time_sampler,
    velocity_profile,
)
from torchrl_flowvla.components.diagnostics import gaussian_mixture_velocity_loss
from torchrl_flowvla.components.keys import FLOW_TIME, SAMPLE, VELOCITY

B, H, A = 4, 3, 5


class Elementwise(nn.Module):
    """v = w * x_t + b: each element sees only itself."""

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.ones(H, A) * 0.5)
        self.b = nn.Parameter(torch.zeros(H, A))

    def forward(self, x_t, t):
        return self.w * x_t + self.b


def velocity_module(module=None):
    return TensorDictModule(
        module if module is not None else Elementwise(),
        in_keys=[SAMPLE, FLOW_TIME],
        out_keys=[VELOCITY],
    )


def chunk_batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"action": torch.randn(B, H, A, generator=g)}, [B])


def seeded_loss(**kwargs):
    return FlowMatchingLoss(
        velocity_module(), "uniform", generator=torch.Generator().manual_seed(0), **kwargs
    )


# ---------------------------------------------------------------- 1. NaN in masked targets
def test_nan_in_padded_step_contributes_nothing():
    td = chunk_batch()
    td["action_is_pad"] = torch.zeros(B, H, dtype=torch.bool)
    td["action_is_pad"][1, 2] = True
    clean = seeded_loss()(td)["loss_flow"]
    poisoned = td.clone()
    poisoned["action"][1, 2] = float("nan")
    loss = seeded_loss()
    out = loss(poisoned)["loss_flow"]
    assert torch.isfinite(out) and torch.allclose(out, clean)
    out.backward()
    assert all(torch.isfinite(p.grad).all() for p in loss.parameters() if p.grad is not None)


def test_nan_in_loss_masked_dim_contributes_nothing():
    mask = [1, 1, 1, 0, 0]
    td = chunk_batch()
    clean = seeded_loss(loss_mask=mask)(td)["loss_flow"]
    poisoned = td.clone()
    poisoned["action"][..., 3:] = float("nan")
    loss = seeded_loss(loss_mask=mask)
    out = loss(poisoned)["loss_flow"]
    assert torch.allclose(out, clean)
    out.backward()
    grads = [p.grad for p in loss.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


# ---------------------------------------------------------------- 2. loss_mask values
@pytest.mark.parametrize(
    "mask, needle",
    [
        ([1, -5, 1, 1, 1], "[0, 1]"),
        ([1, float("nan"), 1, 1, 1], "finite"),
        ([0, 0, 0, 0, 0], "no dimension"),
        ([1, 2, 1, 1, 1], "[0, 1]"),
        ([[1, 1]], "1-D"),
    ],
)
def test_bad_loss_mask_values_are_refused(mask, needle):
    with pytest.raises(ValueError, match=__import__("re").escape(needle)):
        seeded_loss(loss_mask=mask)


def test_soft_loss_mask_is_a_weighted_mean():
    td = chunk_batch()
    se = seeded_loss(reduction="none")(td)["loss_flow"]
    w = torch.tensor([1.0, 0.5, 0.0, 0.0, 1.0])
    got = seeded_loss(loss_mask=w)(td)["loss_flow"]
    want = (se * w).sum() / (w.sum() * B * H)
    assert torch.allclose(got, want, atol=1e-6)


# ---------------------------------------------------------------- 3. Euler velocity shape
def test_euler_refuses_a_velocity_of_the_wrong_shape():
    class Squash(nn.Module):
        def forward(self, x_t, t):
            return x_t[..., :1]  # [B, 1] for event (2,): would broadcast silently

    sampler = EulerSampler(velocity_module(Squash()), (2,))
    with pytest.raises(ValueError, match=r"shape \(6, 1\).*expected \(6, 2\)"):
        sampler(TensorDict({}, [6]), fs=3)


# ---------------------------------------------------------------- 4. schedule spec parser
def test_parser_refuses_an_argument_by_position_and_by_name():
    with pytest.raises(ValueError, match="'a' both by position and by name"):
        make_time_sampler("beta(1, b=2, a=3)")


@pytest.mark.parametrize(
    "spec", ["shift(True)", "beta(1, False)", {"name": "shift", "alpha": True}]
)
def test_booleans_are_not_numbers(spec):
    with pytest.raises((ValueError, TypeError), match="boolean"):
        make_time_sampler(spec)


def test_shift_names_base_as_the_bad_argument():
    with pytest.raises(TypeError, match="shift: base must be a time schedule.*base=5"):
        make_time_sampler("shift(4, 5)")


# ---------------------------------------------------------------- 5. NaN in t_grid
def test_nan_in_t_grid_is_refused_by_both_profiles():
    data = chunk_batch()
    with pytest.raises(ValueError, match="finite.*nan"):
        velocity_profile(seeded_loss(), data, [0.0, float("nan")])
    with pytest.raises(ValueError, match="finite.*nan"):
        gaussian_mixture_velocity_loss(
            [0.5, float("nan")], torch.zeros(2, 2), 1.0, torch.tensor([0.5, 0.5])
        )


# ---------------------------------------------------------------- 6. MLP head sizes
@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"hidden_dim": 0}, "hidden_dim=0"),
        ({"time_dim": 0}, "time_dim=0"),
        ({"condition_dim": -1}, "condition_dim=-1"),
        ({"depth": 0}, "depth=0"),
    ],
)
def test_mlp_head_refuses_bad_sizes(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        MLPVelocityHead((2,), **kwargs)


# ---------------------------------------------------------------- 7. openpi default
# covered with its KS and range checks in test_time_samplers.py::test_openpi_default_is_openpis_squeezed_draw


# ---------------------------------------------------------------- 8. missing target key
def test_missing_target_names_the_key_and_the_keys_present():
    td = TensorDict({"obs": torch.zeros(B, 2)}, [B])
    with pytest.raises(ValueError, match=r"target 'action' is missing.*'obs'"):
        seeded_loss()(td)


# ---------------------------------------------------------------- 9. integer target
def test_integer_target_must_be_floating_point():
    td = TensorDict({"action": torch.ones(B, H, A, dtype=torch.long)}, [B])
    with pytest.raises(TypeError, match="floating-point.*torch.int64"):
        seeded_loss()(td)


# ---------------------------------------------------------------- 10. EulerSampler(None)
def test_euler_sampler_needs_a_tensordict_module():
    with pytest.raises(TypeError, match="velocity_network must be a TensorDict module.*NoneType"):
        EulerSampler(None, (2,))
    with pytest.raises(TypeError, match="condition_encoder"):
        EulerSampler(velocity_module(), (H, A), condition_encoder=nn.Linear(2, 2))


# ---------------------------------------------------------------- 11. event_shape
@pytest.mark.parametrize("shape", [(-2,), (0, 3), ()])
def test_event_shape_is_validated(shape):
    with pytest.raises(ValueError, match="event_shape"):
        EulerSampler(velocity_module(), shape)


# ---------------------------------------------------------------- 12. loss_mask as a string
def test_string_loss_mask_is_a_type_error():
    with pytest.raises(TypeError, match="loss_mask.*'11011'"):
        seeded_loss(loss_mask="11011")


# ---------------------------------------------------------------- 13. negative sample shape
@pytest.mark.parametrize("spec", ["uniform", "beta(1, 2)", "shift(3)", "pure_noise", "openpi()"])
def test_negative_sample_shape_is_refused(spec):
    with pytest.raises(ValueError, match=r"shape=\(-1,\)"):
        make_time_sampler(spec).sample((-1,))


# ---------------------------------------------------------------- 14. LinearPath time length
def test_linear_path_names_both_shapes():
    x = torch.zeros(4, 2)
    with pytest.raises(ValueError, match=r"\(3,\).*\(4, 2\)"):
        LinearPath.interpolate(x, x, torch.zeros(3))
    with pytest.raises(ValueError, match=r"\(3,\).*\(4, 2\)"):
        LinearPath.x1_hat(x, x, torch.zeros(3))


def test_one_dataset_error_for_the_package():
    import torchrl_flowvla.io
    from torchrl_flowvla.data.mnist import DatasetError as MnistError
    from torchrl_flowvla.io import DatasetError as DemosError

    assert MnistError is DemosError is torchrl_flowvla.io.DatasetError
    assert issubclass(DemosError, ValueError)


def test_moved_statistics():
    from torchrl_flowvla.evaluation.statistics import (
        mean_pairwise_distance,
        mode_hit_rate,
        profile_follows,
    )

    x = torch.tensor([[0.0, 0.0], [3.0, 4.0], [0.0, 0.0]])
    assert mean_pairwise_distance(x) == pytest.approx((5 + 5 + 0) * 2 / 6)
    means = torch.tensor([[0.0, 0.0], [10.0, 0.0]])
    weights = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    hits = mode_hit_rate(
        torch.tensor([[0.1, 0.0], [0.1, 0.0]]), torch.tensor([0, 1]), means, 0.5, weights
    )
    assert hits == 0.5  # the second sample sits on a mode its condition does not allow
    oracle = torch.tensor([4.0, 2.0, 1.0])
    assert profile_follows(oracle * 1.1, oracle, min_corr=0.9, max_rel_gap=0.25)[0]
    assert not profile_follows(oracle.flip(0), oracle, min_corr=0.9, max_rel_gap=0.25)[0]


def test_is_int_is_an_integer_but_not_a_bool():
    import numpy as np

    from torchrl_flowvla._checks import is_int

    assert is_int(3) and is_int(np.int64(3)) and is_int(0)
    assert not is_int(True) and not is_int(3.0) and not is_int("3") and not is_int(None)


@pytest.mark.parametrize(
    "module, argv, message",
    [
        ("torchrl_flowvla.lever_table", [], "root=DIR is required"),
        ("torchrl_flowvla.lever_table", ["--baseline", "x"], r"unknown option\(s\)"),
        ("torchrl_flowvla.seed_table", ["out=/tmp/x"], r"runs=\[DIR,DIR,...\] is required"),
        ("torchrl_flowvla.training_curve", ["--run", "x"], r"unknown option\(s\)"),
        ("torchrl_flowvla.export_lerobot", ["out=/tmp/x"], "demos=DIR .* are required"),
        (
            "torchrl_flowvla.export_lerobot",
            ["demos=/tmp/x", "out=/tmp/y", "version=v9"],
            r"version must be one of \('v2.1', 'v3.0'\), got 'v9'",
        ),
        ("torchrl_flowvla.contact_sheets", ["--out", "x"], r"unknown option\(s\)"),
    ],
)
def test_every_package_command_takes_key_value_options_and_names_a_bad_one(module, argv, message):
    """The package's one CLI dialect (``key=value``, as Hydra's): a missing or unknown option
    is refused by name before any work."""
    import importlib

    with pytest.raises(SystemExit, match=message):
        importlib.import_module(module).main(argv)


@pytest.mark.parametrize(
    "old, message",
    [
        ("torchrl_flowvla.evaluation.levers", "root=DIR is required"),
        ("torchrl_flowvla.evaluation.seeds", "runs=\\[DIR,DIR,...\\] is required"),
        ("torchrl_flowvla.data.lerobot_format", "demos=DIR .* are required"),
    ],
)
def test_a_command_moved_out_of_the_library_still_runs_from_its_old_path(old, message):
    """``python -m <old library path>`` runs the command from its home (the library module
    itself parses no arguments)."""
    import re
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", old], capture_output=True, text=True, timeout=300)
    assert done.returncode != 0 and re.search(message, done.stderr), done.stderr[-2000:]
    assert not hasattr(__import__(old, fromlist=["main"]), "main")
