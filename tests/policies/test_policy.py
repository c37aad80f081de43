"""FlowVLAPolicy: config checks, schema checks, prefix cache, masking, paired decoding, and
the same policy on TabletopEnv, a ParallelEnv, a LiberoEnv-schema fake and ToyVLAEnv."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.components.keys import NOISE
from torchrl_flowvla.envs import make_env, suite_tasks
from torchrl_flowvla.policies import (
    FlowVLAConfig,
    FlowVLAPolicy,
    SchemaError,
    actor_transforms,
    make_actor,
)
from torchrl_flowvla.policies.modules import ACTION_NORM, PREFIX_MASK, PREFIX_TOKENS

INSTRUCTIONS = [s.instruction for s in suite_tasks("goal")]
VOCAB = WordTokenizer.build_vocab(INSTRUCTIONS)
SMALL = dict(d_model=32, depth=2, heads=2, mlp_dim=64, encoder_width=8, vocab=VOCAB)


def policy(seed=0, **kwargs) -> FlowVLAPolicy:
    torch.manual_seed(seed)
    return FlowVLAPolicy(FlowVLAConfig(**{**SMALL, **kwargs}))


def batch(B=3, S=64, action_dim=4, state_dim=8, H=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    image = lambda: torch.randint(0, 256, (B, 3, S, S), dtype=torch.uint8, generator=g)  # noqa: E731
    return TensorDict(
        {
            "observation": {
                "image": image(),
                "wrist_image": image(),
                "state": torch.randn(B, state_dim, generator=g),
            },
            "language_instruction": NonTensorStack(*INSTRUCTIONS[:B]),
            "vla_action": {"chunk": torch.rand(B, H, action_dim, generator=g) * 2 - 1},
            "action_is_pad": torch.zeros(B, H, dtype=torch.bool),
        },
        [B],
    )


# ------------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"H": 0}, "H must be an integer >= 1"),
        ({"model_action_dim": 3}, "model_action_dim \\(3\\) must be >= action_dim \\(4\\)"),
        ({"drop": ["image", "smell"]}, "unknown components \\['smell'\\]"),
        ({"cameras": ["image", "top"]}, "cameras must be distinct names"),
        ({"cameras": []}, "cameras must be distinct names"),
        ({"schedule": "cosine"}, "schedule='cosine'"),
        ({"tokens_per_camera": 10}, "perfect square"),
        ({"d_model": 30, "heads": 4}, "divisible by heads"),
        ({"normalization": "minmax"}, "normalization"),
        ({"drop": ["image", "wrist", "language", "state"]}, "leaves no condition component"),
        ({"fs": 0}, "fs must be an integer >= 1"),
    ],
)
def test_config_refuses_bad_values(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        FlowVLAConfig(**{**SMALL, **kwargs})


def test_config_round_trips_through_a_dict():
    cfg = FlowVLAConfig(**SMALL, drop=["state"], schedule="shift(4)")
    assert FlowVLAConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.schedule == "shift(4.0, uniform)"
    assert cfg.components == ("image", "wrist", "language")
    with pytest.raises(ValueError, match="unknown fields \\['bogus'\\]"):
        FlowVLAConfig.from_dict({**cfg.to_dict(), "bogus": 1})


def test_make_actor_checks_r_against_H():
    pol = policy(H=10)
    assert make_actor(pol, 5).replan_interval == 5
    for r in (0, 11, 2.5):
        with pytest.raises(ValueError, match="replan_steps must be an integer in \\[1, H=10\\]"):
            make_actor(pol, r)


# ---------------------------------------------------------------------------- bad inputs
def test_observation_errors_name_the_problem():
    pol = policy()
    td = batch()
    with pytest.raises(SchemaError, match="lacks \\('observation', 'wrist_image'\\)"):
        pol(td.exclude(("observation", "wrist_image")))
    small = batch(S=32)
    with pytest.raises(SchemaError, match="expects uint8 \\(3, 64, 64\\)"):
        pol(small)
    floaty = batch()
    floaty["observation", "image"] = floaty["observation", "image"].float()
    with pytest.raises(SchemaError, match="torch.float32"):
        pol(floaty)
    with pytest.raises(SchemaError, match="state_dim=8"):
        pol(batch(state_dim=9))


def test_norm_stats_widths_must_match():
    pol = policy()
    good = {
        "action": {"q01": [-1] * 4, "q99": [1] * 4, "mean": [0] * 4, "std": [1] * 4},
        "state": {"q01": [-1] * 8, "q99": [1] * 8, "mean": [0] * 8, "std": [1] * 8},
    }
    pol.set_norm_stats(good)
    bad = {**good, "action": {**good["action"], "q99": [1] * 7}}
    with pytest.raises(SchemaError, match="action.q99 have width 7, the config expects 4"):
        pol.set_norm_stats(bad)
    with pytest.raises(SchemaError, match="lack the group 'state'"):
        pol.set_norm_stats({"action": good["action"]})


def test_normalization_modes_and_output_clipping():
    stats = {
        "action": {"q01": [0, 0, 0, -2], "q99": [2, 4, 2, 2], "mean": [1] * 4, "std": [2] * 4},
        "state": {"q01": [0] * 8, "q99": [1] * 8, "mean": [0] * 8, "std": [1] * 8},
    }
    pol = policy(action_low=-3.0, action_high=3.0)
    pol.set_norm_stats(stats)
    raw = torch.tensor([[[0.0, 0.0, 2.0, 2.0]]])
    x = pol.normalize_chunk(raw)
    assert x.shape == (1, 1, 32) and (x[..., 4:] == 0).all()
    assert torch.allclose(x[..., :4], torch.tensor([-1.0, -1.0, 1.0, 1.0]))
    assert torch.allclose(pol.unnormalize_chunk(x), raw)
    assert pol.unnormalize_chunk(torch.full((1, 1, 32), 10.0)).max() == 3.0  # clipped
    z = policy(normalization="zscore")
    z.set_norm_stats(stats)
    assert torch.allclose(z.normalize_chunk(raw)[..., :4], torch.tensor([-0.5, -0.5, 0.5, 0.5]))


# ------------------------------------------------------------------------ decoding checks
def test_prefix_cache_matches_uncached_decoding():
    pol = policy(dropout=0.0).eval()
    td = batch()
    x0 = torch.randn(3, 10, 32, generator=torch.Generator().manual_seed(3))
    outs = []
    for cache in (True, False):
        work = td.select(*pol.encoder.in_keys).set(NOISE, x0)
        outs.append(pol.sampler(cache)(work, fs=5)[ACTION_NORM])
    assert torch.allclose(outs[0], outs[1], atol=1e-5)
    assert not torch.allclose(outs[0], x0)


def test_same_generator_same_chunk_and_paired_noise():
    pol = policy()
    td = batch()
    a = pol(td.clone(), generator=torch.Generator().manual_seed(1))["vla_action", "chunk"]
    b = pol(td.clone(), generator=torch.Generator().manual_seed(1))["vla_action", "chunk"]
    c = pol(td.clone(), generator=torch.Generator().manual_seed(2))["vla_action", "chunk"]
    assert a.shape == (3, 10, 4) and torch.equal(a, b) and not torch.equal(a, c)
    # paired decoding: fs=1 and fs=10 from the same x0 entry
    x0 = torch.randn(3, 10, 32, generator=torch.Generator().manual_seed(5))
    one = pol(td.clone().set(NOISE, x0), fs=1)["vla_action", "chunk"]
    one_again = pol(td.clone().set(NOISE, x0), fs=1)["vla_action", "chunk"]
    ten = pol(td.clone().set(NOISE, x0), fs=10)["vla_action", "chunk"]
    assert torch.equal(one, one_again) and not torch.equal(one, ten)
    with pytest.raises(ValueError, match="fs \\(flow steps\\) must be an integer >= 1"):
        pol(td.clone(), fs=0)


def test_query_leaves_the_callers_mode_and_needs_no_grad():
    pol = policy(dropout=0.1).train()
    out = pol(batch())
    assert pol.training and all(m.training for m in pol.modules())
    assert not out["vla_action", "chunk"].requires_grad
    pol.eval()
    pol(batch())
    assert not pol.training


def test_padded_dims_get_no_gradient_when_masked():
    for supervise_padded in (False, True):
        pol = policy(supervise_padded=supervise_padded)
        loss = pol.loss_module()
        loss(batch())["loss_flow"].backward()
        grad = pol.head.action_out.weight.grad
        assert grad[:4].abs().sum() > 0
        assert (grad[4:].abs().sum() == 0) == (not supervise_padded)


def test_loss_trains_the_policys_own_parameters():
    pol = policy()
    loss = pol.loss_module("uniform")
    opt = torch.optim.SGD(pol.parameters(), lr=0.1)
    before = pol.encoder.cameras["image"].proj.weight.detach().clone()
    loss(batch())["loss_flow"].backward()
    opt.step()
    assert not torch.equal(before, pol.encoder.cameras["image"].proj.weight)
    assert loss.time_sampler.spec == "uniform"


def test_dropped_component_adds_no_tokens_and_masking_keeps_them():
    full = policy()
    n_full = full.encoder(batch())[PREFIX_TOKENS].shape[1]
    dropped = policy(drop=["wrist"])
    assert dropped.encoder(batch())[PREFIX_TOKENS].shape[1] == n_full - 16
    assert ("observation", "wrist_image") not in dropped.in_keys
    full.mask_components(["wrist", "state"])
    td = full.encoder(batch())
    assert td[PREFIX_TOKENS].shape[1] == n_full
    mask = td[PREFIX_MASK]
    assert not mask[:, 16:32].any() and not mask[:, -1].any() and mask[:, :16].all()
    with pytest.raises(ValueError, match="cannot mask \\['wrist'\\]"):
        dropped.mask_components(["wrist"])


def test_unknown_words_map_to_unk():
    tok = WordTokenizer(VOCAB)
    ids, valid = tok.encode(["Put the RED block, on the zebra!"], 12)
    words = WordTokenizer.split("Put the RED block, on the zebra!")
    assert words == ["put", "the", "red", "block", ",", "on", "the", "zebra", "!"]
    assert ids[0, 7] == WordTokenizer.UNK and ids[0, 2] == tok.index["red"]
    assert valid[0].sum() == 9
    td = batch()
    td["language_instruction"] = NonTensorStack("fly to the moon", "", "put the red block")
    assert policy()(td)["vla_action", "chunk"].isfinite().all()


def test_checkpoint_round_trip_refuses_another_config(tmp_path):
    pol = policy()
    path = tmp_path / "policy.pt"
    pol.save(path)
    loaded = FlowVLAPolicy.from_checkpoint(path, expect=pol.config)
    td = batch()
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    assert torch.equal(
        pol(td.clone(), generator=g())["vla_action", "chunk"],
        loaded(td.clone(), generator=g())["vla_action", "chunk"],
    )
    with pytest.raises(SchemaError, match="'H': \\(10, 5\\)"):
        FlowVLAPolicy.from_checkpoint(path, expect=pol.config.replace(H=5))
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(SchemaError, match="cannot load"):
        FlowVLAPolicy.from_checkpoint(path)


# --------------------------------------------------------------------------- environments
class FakeLiberoEnv(EnvBase):
    """An env with exactly LiberoEnv's specs: 7-D action, 8-D state, two uint8 cameras."""

    def __init__(self, image_size=64):
        super().__init__(batch_size=torch.Size([]))
        s = image_size
        image = Unbounded((3, s, s), dtype=torch.uint8)
        self.observation_spec = Composite(
            observation=Composite(
                image=image, wrist_image=image.clone(), state=Unbounded((8,)), shape=()
            ),
            language_instruction=NonTensor(shape=(), example_data="put the red block on the plate"),
            success=Categorical(2, dtype=torch.bool, shape=(1,)),
        )
        self.action_spec = Bounded(-1.0, 1.0, (7,))
        self.reward_spec = Unbounded((1,))

    def _obs(self):
        obs = self.observation_spec.rand()
        obs["language_instruction"] = "put the red block on the plate"
        return obs

    def _reset(self, td=None, **kwargs):
        return self._obs().update(self.full_done_spec.zero())

    def _step(self, td):
        out = self._obs().update(self.full_done_spec.zero())
        out["reward"] = torch.zeros(1)
        return out

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def test_runs_on_the_tabletop_env_with_chunked_execution():
    pol = policy(H=10)
    env = TransformedEnv(make_env("goal", 2), actor_transforms(pol))
    pol.check_env(env)
    rollout = env.rollout(12, policy=make_actor(pol, 5))
    assert rollout["action"].shape == (12, 4)
    assert rollout["action"].abs().max() <= 1.0
    env.close()


def test_batched_parallel_env_rollout_h10_r5():
    pol = policy(H=10)
    env = TransformedEnv(
        ParallelEnv(
            2, [partial(make_env, "goal", 0), partial(make_env, "goal", 4)], mp_start_method="spawn"
        ),
        actor_transforms(pol),
    )
    rollout = env.rollout(12, policy=make_actor(pol, 5))
    chunks = rollout["vla_action", "chunk"]
    assert rollout["action"].shape == (2, 12, 4)
    counter = rollout["counter"].reshape(2, 12)
    assert (counter == torch.arange(12) % 5 + 1).all()
    for k in range(12):
        assert torch.equal(rollout["action"][:, k], chunks[:, k, k % 5])
    env.close()


def test_runs_on_a_libero_schema_env_with_7d_actions():
    env = FakeLiberoEnv()
    check_env_specs(env)
    pol = policy(action_dim=7)
    pol.check_env(env)
    menv = TransformedEnv(env, actor_transforms(pol))
    rollout = menv.rollout(4, policy=make_actor(pol, 2))
    assert rollout["action"].shape == (4, 7)
    with pytest.raises(SchemaError, match="action has width 7.*action_dim=4"):
        policy().check_env(env)
    with pytest.raises(SchemaError, match="expects \\(3, 32, 32\\)"):
        policy(action_dim=7, image_size=32).check_env(env)


def test_runs_on_torchrls_toy_vla_env():
    from torchrl.envs.custom.vla import ToyVLAEnv

    env = ToyVLAEnv()
    vocab = WordTokenizer.build_vocab([env.reset()["language_instruction"]])
    torch.manual_seed(0)
    pol = FlowVLAPolicy(
        FlowVLAConfig(
            H=4,
            cameras=["image"],
            image_size=16,
            state_dim=6,
            vocab=vocab,
            **{k: v for k, v in SMALL.items() if k != "vocab"},
        )
    )
    pol.check_env(env)
    rollout = TransformedEnv(env, actor_transforms(pol)).rollout(6, policy=make_actor(pol, 2))
    assert rollout["action"].shape == (6, 4)


def test_runs_in_a_torchrl_collector():
    from torchrl.collectors import Collector

    pol = policy(H=10)
    env = TransformedEnv(make_env("goal", 1), actor_transforms(pol))
    collector = Collector(env, make_actor(pol, 4), frames_per_batch=8, total_frames=16)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["action"].shape == (8, 4)
    counter = torch.cat([b["counter"] for b in batches]).flatten()
    assert counter.tolist() == [k % 4 + 1 for k in range(16)]


def test_noise_scale_is_a_per_call_decoding_temperature():
    pol = policy().eval()
    td = batch()
    x0 = torch.randn(3, 10, 32, generator=torch.Generator().manual_seed(5))
    zero = [
        pol(td.clone(), fs=10, generator=torch.Generator().manual_seed(s), noise_scale=0.0)
        for s in (1, 2)
    ]
    assert torch.equal(zero[0]["vla_action", "chunk"], zero[1]["vla_action", "chunk"])
    one = pol(td.clone().set(NOISE, x0), fs=10)["vla_action", "chunk"]
    assert torch.equal(
        one, pol(td.clone().set(NOISE, x0), fs=10, noise_scale=1.0)["vla_action", "chunk"]
    )
    half = pol(td.clone().set(NOISE, x0), fs=10, noise_scale=0.5)["vla_action", "chunk"]
    assert torch.equal(half, pol(td.clone().set(NOISE, 0.5 * x0), fs=10)["vla_action", "chunk"])
    assert not [k for k in vars(pol) if k.startswith("_call")]  # nothing stays on the policy
    with pytest.raises(ValueError, match="noise_scale must be a finite number >= 0"):
        pol(td.clone(), noise_scale=-1.0)
