"""The competence levers (issue 24), each off by default: image augmentation in the loader,
FiLM language conditioning, spatial-softmax keypoint tokens and the task-token grounding
diagnostic. Each: shapes, determinism under a seed, a checkpoint round trip, and the
bit-identical path when it is off."""

from __future__ import annotations

import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from torchrl_flowvla.components.encoders import (
    CameraEncoder,
    FiLM,
    LanguageKeypoints,
    SpatialSoftmax,
    TaskTokenizer,
    WordTokenizer,
)
from torchrl_flowvla.data.chunk_loader import augment_images
from torchrl_flowvla.envs import suite_tasks
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy

INSTRUCTIONS = [s.instruction for s in suite_tasks("goal")]
SMALL = dict(d_model=32, depth=1, heads=2, mlp_dim=32, encoder_width=4, H=4)


def make(seed=0, **kwargs) -> FlowVLAPolicy:
    tok = TaskTokenizer if kwargs.get("language_mode") == "task" else WordTokenizer
    torch.manual_seed(seed)
    return FlowVLAPolicy(FlowVLAConfig(**SMALL, vocab=tok.build_vocab(INSTRUCTIONS), **kwargs))


def obs(B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    img = lambda: torch.randint(0, 256, (B, 3, 64, 64), dtype=torch.uint8, generator=g)  # noqa: E731
    return TensorDict(
        {
            "observation": {
                "image": img(),
                "wrist_image": img(),
                "state": torch.randn(B, 8, generator=g),
            },
            "language_instruction": NonTensorStack(*INSTRUCTIONS[:B]),
        },
        [B],
    )


def chunk(policy, td, seed=1):
    return policy(td.clone(), generator=torch.Generator().manual_seed(seed))["vla_action", "chunk"]


# ----------------------------------------------------------------------- off is unchanged
def test_levers_off_build_the_same_parameters_and_outputs_as_before():
    """Off, the config has the same parameters in the same init order: a default policy and
    one with every lever at its off value are the same network, bit for bit."""
    a = make()
    b = make(
        pooling="avg", film=False, language_mode="words", language_keypoints=0, aux_target_weight=0
    )
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not any("film" in k or "logits" in k for k in sa)
    assert torch.equal(chunk(a, obs()), chunk(b, obs()))


def test_loader_without_augmentation_draws_what_it_drew_before(tmp_path):
    pytest.importorskip("dm_control")
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
    from torchrl_flowvla.data.tabletop_demos import write_demos

    write_demos(
        tmp_path / "d", suites=["goal"], tasks=[0], n_per_task=2, num_workers=1, progress=False
    )
    demos = TabletopDemos(tmp_path / "d")
    plain = demos.chunk_loader(4, 6, seed=3)
    off = demos.chunk_loader(4, 6, seed=3, random_shift=0, color_jitter=0.0)
    on = demos.chunk_loader(4, 6, seed=3, random_shift=4, color_jitter=0.2)
    a, b, c = plain.sample(), off.sample(), on.sample()
    for key in [("observation", "image"), ("observation", "wrist_image"), ("vla_action", "chunk")]:
        assert torch.equal(a[key], b[key])
    assert torch.equal(a["vla_action", "chunk"], c["vla_action", "chunk"])  # same steps drawn
    assert not torch.equal(a["observation", "image"], c["observation", "image"])
    assert c["observation", "image"].dtype == torch.uint8
    # resumable: the generator state replays the augmented batch exactly
    state = on.state_dict()
    nxt = on.sample()
    on.load_state_dict(state)
    again = on.sample()
    assert torch.equal(nxt["observation", "image"], again["observation", "image"])
    with pytest.raises(ValueError, match="random_shift must be an integer >= 0, got -1"):
        demos.chunk_loader(4, 6, random_shift=-1)
    with pytest.raises(ValueError, match="color_jitter must be a number in \\[0, 1\\), got 1.5"):
        demos.chunk_loader(4, 6, color_jitter=1.5)


def test_decision_step_weighting_draws_the_first_steps_more_often(tmp_path):
    """``early_steps``/``early_weight``: off, the same batches as a plain loader (bit for
    bit); on, the first steps of each episode come ``w`` times as often, the draws are
    seeded and a restored generator state replays them."""
    pytest.importorskip("dm_control")
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
    from torchrl_flowvla.data.tabletop_demos import write_demos

    write_demos(
        tmp_path / "d", suites=["goal"], tasks=[0], n_per_task=2, num_workers=1, progress=False
    )
    demos = TabletopDemos(tmp_path / "d")
    n_episodes, total = len(demos.manifest["episodes"]), len(demos)
    plain = demos.chunk_loader(4, 512, seed=3).sample()
    for off in ({"early_steps": 0, "early_weight": 4.0}, {"early_steps": 5, "early_weight": 1}):
        same = demos.chunk_loader(4, 512, seed=3, **off).sample()
        for key in ["step", ("vla_action", "chunk"), ("observation", "image")]:
            assert torch.equal(plain[key], same[key]), (off, key)
    k, w = 5, 8.0
    loader = demos.chunk_loader(4, 4096, seed=3, early_steps=k, early_weight=w)
    batch = loader.sample()
    assert batch["vla_action", "chunk"].shape == (4096, 4, 4)
    in_episode = batch["step"].reshape(-1)  # the step's index in its episode
    early = (in_episode < k).double().mean().item()
    n_early = k * n_episodes
    expected = w * n_early / (w * n_early + total - n_early)
    base = n_early / total
    assert abs(early - expected) < 0.04 and early > 3 * base, (early, expected, base)
    again = demos.chunk_loader(4, 4096, seed=3, early_steps=k, early_weight=w).sample()
    assert torch.equal(batch["step"], again["step"])  # seeded
    state = loader.state_dict()
    nxt = loader.sample()
    loader.load_state_dict(state)
    assert torch.equal(nxt["step"], loader.sample()["step"])  # a checkpoint resumes it
    with pytest.raises(ValueError, match="need sampling='steps', got 'episodes'"):
        demos.chunk_loader(4, 6, sampling="episodes", early_steps=5, early_weight=2.0)
    with pytest.raises(ValueError, match="early_weight must be a finite number >= 1, got inf"):
        demos.chunk_loader(4, 6, early_steps=5, early_weight=float("inf"))


# ---------------------------------------------------------------------------- augmentation
def test_random_shift_is_a_crop_of_the_edge_padded_image():
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 256, (5, 3, 16, 16), dtype=torch.uint8, generator=g)
    out = augment_images(x, 2, 0.0, torch.Generator().manual_seed(1))
    assert out.shape == x.shape and out.dtype == torch.uint8
    padded = torch.nn.functional.pad(x.float(), (2,) * 4, mode="replicate").to(torch.uint8)
    for i in range(5):  # each sample is one of the 25 crops of its padded image
        crops = [padded[i, :, dy : dy + 16, dx : dx + 16] for dy in range(5) for dx in range(5)]
        assert any(torch.equal(out[i], c) for c in crops)
    same = augment_images(x, 2, 0.0, torch.Generator().manual_seed(1))
    assert torch.equal(out, same)  # seeded: deterministic
    assert not torch.equal(out, augment_images(x, 2, 0.0, torch.Generator().manual_seed(2)))


def test_color_jitter_stays_in_range_and_is_mild():
    x = torch.full((64, 3, 8, 8), 128, dtype=torch.uint8)
    x[:, :, :4] = 64
    out = augment_images(x, 0, 0.1, torch.Generator().manual_seed(0))
    assert out.dtype == torch.uint8
    ratio = out.float().mean(dim=(1, 2, 3)) / x.float().mean(dim=(1, 2, 3))
    assert 0.89 <= ratio.min() and ratio.max() <= 1.11  # brightness within 1 +- j
    assert ratio.std() > 0.01  # drawn per sample


# ----------------------------------------------------------------------------- FiLM
def test_film_starts_as_the_identity_and_learns_to_modulate():
    film = FiLM(8, 4)
    h, c = torch.randn(2, 4, 5, 5), torch.randn(2, 8)
    assert torch.equal(film(h, c), h)
    torch.nn.init.normal_(film.proj.weight)
    assert not torch.allclose(film(h, c), h)


def test_film_policy_decodes_and_its_instruction_changes_the_image_tokens():
    p = make(film=True)
    assert any("film" in k for k in p.state_dict())
    for enc in p.encoder.cameras.values():  # perturb away from the identity init
        for layer in enc.film:
            torch.nn.init.normal_(layer.proj.weight, std=0.5)
    td = obs(B=2)
    a = p.encoder(td.clone())["vla_prefix", "tokens"][:, :16]
    td2 = td.clone()
    td2["language_instruction"] = NonTensorStack(*INSTRUCTIONS[2:4])
    b = p.encoder(td2)["vla_prefix", "tokens"][:, :16]
    assert not torch.allclose(a, b)  # the camera tokens read the instruction
    assert chunk(p, td).shape == (2, 4, 4)
    # masking the language at evaluation also removes its modulation
    p.mask_components(["language"])
    a = p.encoder(td.clone())["vla_prefix", "tokens"][:, :16]
    b = p.encoder(td2)["vla_prefix", "tokens"][:, :16]
    assert torch.equal(a, b)


def test_film_needs_the_language_component():
    with pytest.raises(ValueError, match="film=True needs the language component"):
        FlowVLAConfig(**SMALL, vocab=("a",), film=True, drop=["language"])


# ------------------------------------------------------------------------ spatial softmax
def test_spatial_softmax_gives_the_expected_coordinates():
    ss = SpatialSoftmax(1, 1)
    torch.nn.init.ones_(ss.logits.weight)
    torch.nn.init.zeros_(ss.logits.bias)
    x = torch.full((1, 1, 5, 5), -30.0)
    x[0, 0, 0, 4] = 30.0  # top-right corner: x = 1, y = -1
    out = ss(x)
    assert out.shape == (1, 1, 3)
    assert torch.allclose(out[0, 0, 1:], torch.tensor([1.0, -1.0]), atol=1e-4)


def test_spatial_softmax_camera_gives_tokens_per_camera_keypoints():
    enc = CameraEncoder(64, 32, width=4, tokens=16, pooling="spatial_softmax")
    x = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    assert enc(x).shape == (2, 16, 32)
    p = make(pooling="spatial_softmax")
    assert chunk(p, obs()).shape == (3, 4, 4)
    with pytest.raises(ValueError, match="pooling must be one of"):
        FlowVLAConfig(**SMALL, vocab=("a",), pooling="max")


# ------------------------------------------------------------------ language keypoints
def test_language_keypoints_go_where_the_query_matches_the_keys():
    kp = LanguageKeypoints(2, 3, 1, key_dim=1)
    with torch.no_grad():
        kp.keys.weight.zero_()
        kp.keys.weight[0, 0] = 1.0  # the key is channel 0
        kp.keys.bias.zero_()
        kp.queries.weight.zero_()
        kp.queries.weight[0, 0] = 60.0  # the query is 60 * the condition's first entry
        kp.queries.bias.zero_()
    x = torch.zeros(2, 2, 5, 5)
    x[:, 0, 4, 0] = 1.0  # channel 0 lights up at the bottom-left corner: x = -1, y = 1
    x[:, 1] = 7.0
    on, off = torch.tensor([[1.0, 0, 0]]), torch.tensor([[0.0, 0, 0]])
    out = kp(x[:1], on)
    assert out.shape == (1, 1, 2 + 2)
    assert torch.allclose(out[0, 0, 2:], torch.tensor([-1.0, 1.0]), atol=1e-3)
    assert torch.allclose(out[0, 0, 1], torch.tensor(7.0))
    # a query of zero attends uniformly: the map's centre
    assert torch.allclose(kp(x[:1], off)[0, 0, 2:], torch.zeros(2), atol=1e-6)


def test_language_keypoint_tokens_follow_the_instruction_and_the_grid_tokens_do_not():
    p = make(language_keypoints=2)
    td = obs(B=2)
    tokens = p.encoder(td.clone())["vla_prefix", "tokens"]
    plain = make().encoder(td.clone())["vla_prefix", "tokens"]
    assert tokens.shape[1] == plain.shape[1] + 2 * 2  # two more tokens on each camera
    td2 = td.clone()
    td2["language_instruction"] = NonTensorStack(*INSTRUCTIONS[2:4])
    other = p.encoder(td2)["vla_prefix", "tokens"]
    assert torch.equal(tokens[:, :16], other[:, :16])  # the grid does not read the words
    assert not torch.allclose(tokens[:, 16:18], other[:, 16:18])  # the keypoints do
    assert chunk(p, td).shape == (2, 4, 4)
    with pytest.raises(ValueError, match="language_keypoints=2 needs the language component"):
        FlowVLAConfig(**SMALL, vocab=("a",), language_keypoints=2, drop=["language"])
    with pytest.raises(ValueError, match="language_keypoints must be an integer >= 0, got"):
        FlowVLAConfig(**SMALL, vocab=("a",), language_keypoints=-1)


def test_the_target_head_learns_from_its_own_loss_and_needs_its_label():
    p = make(language_keypoints=2, aux_target_weight=0.5)
    assert (
        p.encoder.aux_target is not None and make(language_keypoints=2).encoder.aux_target is None
    )
    td = obs(B=4)
    td["vla_action", "chunk"] = torch.rand(4, 4, 4) * 2 - 1
    td["action_is_pad"] = torch.zeros(4, 4, dtype=torch.bool)
    loss = p.loss_module()
    with pytest.raises(ValueError, match="needs the batch's \\('privileged', 'target_xy'\\)"):
        loss(td.clone())
    td["privileged", "target_xy"] = torch.tensor([[0.1, -0.2], [0.0, 0.1], [-0.1, 0.2], [0.2, 0.0]])
    out = loss(td.clone())
    assert set(out.keys()) >= {"loss_flow", "loss_target", "target_mse"}
    assert torch.allclose(out["loss_target"], 0.5 * out["target_mse"])
    out["loss_target"].backward()
    assert p.encoder.aux_target.weight.grad.abs().sum() > 0
    queries = p.encoder.cameras["image"].keypoints.queries.weight.grad
    assert queries is not None and queries.abs().sum() > 0  # it teaches the instruction's query
    with pytest.raises(ValueError, match="aux_target_weight=1.0 supervises the first language"):
        FlowVLAConfig(**SMALL, vocab=("a",), aux_target_weight=1.0)
    with pytest.raises(ValueError, match="aux_target_weight must be a finite number >= 0"):
        FlowVLAConfig(**SMALL, vocab=("a",), language_keypoints=1, aux_target_weight=-1)


def test_privileged_targets_are_the_named_objects_start_positions(tmp_path):
    """The loader's ``("privileged", "target_xy")``: each sampled step's episode's first
    object's (x, y) in the env's own init state; the draws are the plain loader's."""
    pytest.importorskip("dm_control")
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
    from torchrl_flowvla.data.tabletop_demos import write_demos
    from torchrl_flowvla.envs import make_env

    write_demos(
        tmp_path / "d", suites=["object"], tasks=[1], n_per_task=3, num_workers=1, progress=False
    )
    demos = TabletopDemos(tmp_path / "d")
    plain = demos.chunk_loader(4, 32, seed=2).sample()
    batch = demos.chunk_loader(4, 32, seed=2, privileged_targets=True).sample()
    assert torch.equal(plain["step"], batch["step"]) and torch.equal(
        plain["episode"], batch["episode"]
    )
    env = make_env("object", 1, image_size=64, init_state_mode="cycle", init_set="demo")
    index = {r["episode"]: r["init_index"] for r in demos.manifest["episodes"]}
    for ep, xy in zip(
        batch["episode"].reshape(-1).tolist(), batch["privileged", "target_xy"], strict=True
    ):
        want = torch.as_tensor(env.init_states[index[ep]][:2], dtype=torch.float32)
        assert torch.allclose(xy, want)
    env.close()
    with pytest.raises(ValueError, match="privileged_targets=True needs sampling='steps'"):
        demos.chunk_loader(4, 6, sampling="episodes", privileged_targets=True)


# ------------------------------------------------------------------------- task tokens
def test_task_tokenizer_gives_one_token_per_instruction():
    vocab = TaskTokenizer.build_vocab(INSTRUCTIONS + INSTRUCTIONS[:2])
    assert len(vocab) == len(set(INSTRUCTIONS))
    tok = TaskTokenizer(vocab)
    ids, valid = tok.encode([INSTRUCTIONS[0], INSTRUCTIONS[1], "an unknown task"], 24)
    assert ids.shape == (3, 1) and valid.all()
    assert ids[0, 0] != ids[1, 0] and ids[2, 0] == TaskTokenizer.UNK
    p = make(language_mode="task")
    assert p.encoder(obs())["vla_prefix", "tokens"].shape[1] == 16 * 2 + 1 + 1
    with pytest.raises(ValueError, match="language_mode must be one of"):
        FlowVLAConfig(**SMALL, vocab=("a",), language_mode="ids")


# --------------------------------------------------------------- determinism, round trip
@pytest.mark.parametrize(
    "lever",
    [
        {"film": True},
        {"pooling": "spatial_softmax"},
        {"language_mode": "task"},
        {"language_keypoints": 2},
        {"language_keypoints": 2, "aux_target_weight": 0.5},
    ],
)
def test_each_lever_is_seeded_and_round_trips_a_checkpoint(lever, tmp_path):
    a, b = make(seed=5, **lever), make(seed=5, **lever)
    assert all(
        torch.equal(x, y)
        for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )
    for enc in a.encoder.cameras.values():  # make FiLM non-trivial before the round trip
        for layer in enc.film or []:
            torch.nn.init.normal_(layer.proj.weight, std=0.5)
    a.save(tmp_path / "p.pt")
    c = FlowVLAPolicy.from_checkpoint(tmp_path / "p.pt", expect=a.config)
    assert c.config == a.config
    assert torch.equal(chunk(a, obs()), chunk(c, obs()))


def test_run_keys_do_not_see_the_levers_while_they_are_off():
    """The committed runs keep their keys: the quickstart's config hashes to the key its
    committed run has (44289da5efe3, from before the levers existed, with the dataset
    facts that run recorded), and turning a lever on changes the key."""
    from omegaconf import OmegaConf
    from recipe_utils import recipe_config

    from torchrl_flowvla.experiments import tabletop as train

    dataset = {  # data/quickstart as the writer makes it (mujoco 4.0.1)
        "committed_steps": 7682, "format_version": 2, "suites": ["goal"], "tasks": [0, 1],
        "n_per_task": 50, "image_size": 64, "expert_seed": 0, "init_set": "demo",
        "state_dim": 8, "action_dim": 4,
    }  # fmt: skip
    cfg = recipe_config("tabletop_vla", preset="quick")
    OmegaConf.set_struct(cfg, False)
    assert train.run_key(cfg, dataset) == "44289da5efe3"
    for lever in (
        "policy.film=true",
        "data.random_shift=4",
        "policy.pooling=spatial_softmax",
        "data.early_steps=10 data.early_weight=4",
    ):
        on = recipe_config("tabletop_vla", *lever.split(), preset="quick")
        assert train.run_key(on, dataset) != "44289da5efe3", lever
    kept = recipe_config("tabletop_vla", "train.keep_every=500", preset="quick")
    assert train.run_key(kept, dataset) == "44289da5efe3"  # which checkpoints stay on disk
    for off in ("data.early_steps=10", "data.early_weight=4"):  # one alone is still off
        assert train.run_key(recipe_config("tabletop_vla", off, preset="quick"), dataset) == (
            "44289da5efe3"
        ), off


def test_a_bad_loader_option_is_refused_before_any_data_is_opened():
    from recipe_utils import recipe_config

    from torchrl_flowvla.experiments import tabletop as train

    for override, message in (
        ("data.early_weight=0.5", "data.early_weight must be a finite number >= 1, got 0.5"),
        ("data.early_steps=-2", "data.early_steps must be an integer >= 0, got -2"),
        ("data.random_shift=-1", "data.random_shift must be an integer >= 0, got -1"),
    ):
        cfg = recipe_config(
            "tabletop_vla", override, "data.path=/nonexistent/never-opened", preset="quick"
        )
        with pytest.raises(ValueError, match=message.replace(".", "\\.")):
            train.validate(cfg)


def test_a_100_demo_set_extends_the_50_demo_set():
    """The data lever "100 demos per task": the demo init states are one seeded stream per
    task, so the first 50 of 100 are the 50-demo set's (its demos are unchanged); more than
    100 is refused before any work."""
    import numpy as np

    from torchrl_flowvla.data.tabletop_dataset import MAX_DEMOS_PER_TASK
    from torchrl_flowvla.data.tabletop_demos import write_demos
    from torchrl_flowvla.envs import SUITES, get_task
    from torchrl_flowvla.envs.perturbations import init_state_salt
    from torchrl_flowvla.envs.suites import make_init_states

    assert MAX_DEMOS_PER_TASK == 100
    salt = init_state_salt("demo")
    for suite in SUITES:
        for task in range(10):
            spec = get_task(suite, task)
            hundred = make_init_states(spec, 100, salt=salt)
            assert np.array_equal(hundred[:50], make_init_states(spec, 50, salt=salt))
    with pytest.raises(ValueError, match="n_per_task must be in \\[1, 100\\], got 101"):
        write_demos("/nonexistent/never-written", suites=["goal"], tasks=[6], n_per_task=101)


def test_privileged_targets_refuse_a_dataset_without_init_states():
    """A LeRobot-style source (no init set, no init indices) has no targets to give."""
    from types import SimpleNamespace

    from torchrl_flowvla.data.chunk_loader import target_table
    from torchrl_flowvla.io import DatasetError

    source = SimpleNamespace(
        path="/data/lerobot_like",
        manifest={"config": {}, "episodes": [{"episode": 0, "suite": "goal", "task": 0}]},
    )
    with pytest.raises(
        DatasetError, match="/data/lerobot_like: privileged targets need a tabletop"
    ):
        target_table(source)
