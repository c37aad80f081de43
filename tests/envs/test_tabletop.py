"""Tabletop suites: specs, determinism, experts, perturbations, demos on disk."""

from __future__ import annotations

import json
from functools import partial

import numpy as np
import pytest
import torch
from torchrl.data.vla import validate_vla_tensordict
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_flowvla.data.tabletop_dataset import (
    MANIFEST_CHECKSUM,
    manifest_checksum,
    seal_manifest,
)
from torchrl_flowvla.envs import SUITES, TabletopEnv, make_env, suite_tasks, task_id
from torchrl_flowvla.envs.experts import ScriptedExpert
from torchrl_flowvla.envs.perturbations import ROBUSTNESS_PROBES, make_variant
from torchrl_flowvla.envs.predicates import SETTLE_STEPS, subgoal_pose_done
from torchrl_flowvla.envs.suites import get_task, in_zone, make_init_states
from torchrl_flowvla.envs.tabletop import expert_episode_seed
from torchrl_flowvla.envs.task import TabletopTask, make_control_env, make_physics

LIBERO_KEYS = {
    ("observation", "image"),
    ("observation", "wrist_image"),
    ("observation", "state"),
    "language_instruction",
    "success",
}


def _reset(suite, task, index=0, **kwargs):
    env = make_env(suite, task, init_state_mode="fixed", init_state_index=index, **kwargs)
    td = env.reset()
    return env, td


# ------------------------------------------------------------------------ specs / schema
@pytest.mark.parametrize("suite", SUITES)
def test_check_env_specs_serial(suite):
    env = SerialEnv(2, [partial(make_env, suite, 0), partial(make_env, suite, 9)])
    check_env_specs(env)
    env.close()


@pytest.mark.parametrize("pair", [("spatial", "long"), ("object", "goal")])
def test_check_env_specs_parallel_two_workers_every_suite(pair):
    # every suite shares one spec, so each 2-worker ParallelEnv runs two suites
    env = ParallelEnv(2, [partial(make_env, pair[0], 3), partial(make_env, pair[1], 5)])
    check_env_specs(env)
    rollout = env.rollout(3)
    assert rollout["observation", "image"].shape == (2, 3, 3, 64, 64)
    env.close()


def test_keys_match_libero_env():
    env, td = _reset("object", 2)
    keys = set(env.observation_spec.keys(True, True))
    assert keys == LIBERO_KEYS
    assert td["observation", "image"].dtype == torch.uint8
    assert td["observation", "image"].shape == (3, 64, 64)
    assert td["observation", "state"].dtype == torch.float32
    assert td["success"].shape == (1,) and td["success"].dtype == torch.bool
    assert td["language_instruction"] == "put the blue ball in the basket"
    env.close()


def test_options_image_size_camera_and_step_limit():
    env = make_env("goal", 0, image_size=32, wrist_camera=None, max_steps=3)
    assert ("observation", "wrist_image") not in env.observation_spec.keys(True, True)
    rollout = env.rollout(10)
    assert rollout.shape == (3,)
    assert rollout["observation", "image"].shape == (3, 3, 32, 32)
    assert bool(rollout[-1]["next", "truncated"])
    env.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(suite="nope", task=0), "suite"),
        (dict(suite="goal", task=10), "task"),
        (dict(suite="goal", task=0, perturbation="wobble"), "perturbation"),
        (dict(suite="goal", task=0, image_size=3), "image_size"),
        (dict(suite="goal", task=0, camera="top"), "camera"),
        (dict(suite="goal", task=0, init_state_index=50), "init_state_index"),
        (dict(suite="goal", task=0, init_state_mode="shuffle"), "init_state_mode"),
        (dict(suite="spatial", task=0, perturbation="swap_positions"), "identical"),
    ],
)
def test_bad_arguments_fail_clearly(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_env(**kwargs)


# ---------------------------------------------------------------------------- init states
def test_init_states_are_deterministic():
    for suite in SUITES:
        for spec in suite_tasks(suite):
            states = make_init_states(spec)
            np.testing.assert_array_equal(states, make_init_states(spec))
            # 50 distinct states: no two init states of a task coincide
            assert len({s.tobytes() for s in states}) == states.shape[0] == 50
    a_env, a = _reset("spatial", 4, index=7)
    b_env, b = _reset("spatial", 4, index=7)
    c_env, c = _reset("spatial", 4, index=8)
    assert torch.equal(a["observation", "image"], b["observation", "image"])
    assert torch.equal(a["observation", "wrist_image"], b["observation", "wrist_image"])
    assert torch.equal(a["observation", "state"], b["observation", "state"])
    assert not torch.equal(a["observation", "image"], c["observation", "image"])
    for env in (a_env, b_env, c_env):
        env.close()


def test_cycle_mode_walks_the_init_states():
    env = make_env("goal", 3, init_state_mode="cycle", init_state_index=48)
    images = [env.reset()["observation", "image"] for _ in range(3)]
    _, first = _reset("goal", 3, index=0)
    assert torch.equal(images[2], first["observation", "image"])  # 48, 49, then 0
    env.close()


# -------------------------------------------------------------------------------- experts
def _expert_episodes(spec, indices, seed_of):
    """Runs the expert (physics only) from each init state; returns the successes."""
    physics = make_physics(spec)
    task = TabletopTask(spec)
    env = make_control_env(physics, task)
    states = make_init_states(spec)
    wins = []
    for index in indices:
        task.init_state = states[index]
        env.reset()
        expert = ScriptedExpert(spec, seed=seed_of(index))
        for _ in range(spec.step_limit):
            if env.step(expert.act(physics)).last():
                break
        wins.append(task.last_success)
    return wins


@pytest.mark.parametrize("suite", SUITES)
def test_expert_succeeds_on_a_sample_of_init_states(suite):
    for spec in suite_tasks(suite):
        indices = (spec.index, 49 - spec.index)
        seed_of = partial(expert_episode_seed, spec.suite, spec.index)  # the writer's seeds
        wins = _expert_episodes(spec, indices, seed_of)
        assert all(wins), f"expert failed {spec.name} on init states {indices}: {wins}"


def test_expert_through_the_torchrl_env():
    env = make_env("long", 8, expert=True)
    rollout = env.rollout(400, policy=lambda td: td.set("action", td["expert", "action"]))
    assert bool(rollout[-1]["next", "success"])
    assert bool(rollout[-1]["next", "terminated"])
    assert rollout.shape[0] < env.max_steps
    env.close()


def test_expert_demos_vary_with_the_seed():
    spec = get_task("goal", 0)
    runs = []
    for seed in (0, 1):
        physics = make_physics(spec)
        task = TabletopTask(spec)
        env = make_control_env(physics, task)
        task.init_state = make_init_states(spec)[0]
        env.reset()
        expert = ScriptedExpert(spec, seed=seed)
        actions = []
        for _ in range(30):
            actions.append(expert.act(physics))
            env.step(actions[-1])
        runs.append(np.stack(actions))
    assert not np.allclose(runs[0], runs[1])


# -------------------------------------------------------------------------- perturbations
def _positions(env):
    return np.stack([env.physics.named.data.xpos[o.name] for o in env.spec.objects[:2]])


EXPECTED_CHANGES = {
    # probe: (agentview changes, wrist changes, instruction changes, object positions change)
    "camera_shift": (True, False, False, False),
    "lighting": (True, True, False, False),
    "table_texture": (True, True, False, False),
    "object_colour": (True, None, True, False),
    "distractor": (True, None, False, False),
    "init_noise": (True, None, False, True),
    "paraphrase": (False, False, True, False),
    "swap_positions": (True, None, False, True),
    "changed_task": (False, False, True, False),
}


@pytest.mark.parametrize("probe", ROBUSTNESS_PROBES)  # layout_shuffle: test_suite_versions.py
def test_each_probe_changes_what_it_claims_and_nothing_else(probe):
    agent_changes, wrist_changes, text_changes, pos_changes = EXPECTED_CHANGES[probe]
    base_env, base = _reset("goal", 4, index=5)
    env, new = _reset("goal", 4, index=5, perturbation=probe)
    changed = lambda key: not torch.equal(base[key], new[key])  # noqa: E731
    assert changed(("observation", "image")) == agent_changes
    if wrist_changes is not None:
        assert changed(("observation", "wrist_image")) == wrist_changes
    assert (base["language_instruction"] != new["language_instruction"]) == text_changes
    assert torch.equal(base["observation", "state"], new["observation", "state"])
    moved = not np.allclose(_positions(base_env), _positions(env), atol=1e-6)
    assert moved == pos_changes
    if probe == "swap_positions":
        np.testing.assert_allclose(
            _positions(env)[::-1, :2], _positions(base_env)[:, :2], atol=2e-3
        )
    if probe == "changed_task":
        assert env.goals != base_env.goals
    else:
        assert env.goals == base_env.goals
    if probe == "distractor":
        assert len(env.spec.objects) == len(base_env.spec.objects) + 1
    base_env.close()
    env.close()


def _run_expert(spec, goals, expert_goals, index, look=None, init_states=None):
    """Runs the expert for ``expert_goals`` while success is judged on ``goals``; returns
    whether the episode succeeded. Stops a few steps after the expert is done."""
    physics = make_physics(spec, look)
    task = TabletopTask(spec, goals)
    env = make_control_env(physics, task)
    states = make_init_states(spec) if init_states is None else init_states
    task.init_state = states[index]
    env.reset()
    expert = ScriptedExpert(
        spec, expert_goals, seed=expert_episode_seed(spec.suite, spec.index, index)
    )
    idle = 0
    for _ in range(spec.step_limit):
        if env.step(expert.act(physics)).last():
            return True
        idle = idle + 1 if expert.done else 0
        if idle > 10:
            break
    return task.last_success


@pytest.mark.parametrize("suite", SUITES)
def test_changed_task_is_not_solved_by_the_original_behaviour(suite):
    for spec in suite_tasks(suite):
        variant = make_variant(spec, "changed_task")
        # the original task's expert, judged on the changed task: never succeeds
        assert not _run_expert(spec, variant.goals, spec.goals, spec.index), spec.name
        # ... while the changed task is solvable in the same scene
        assert _run_expert(spec, variant.goals, variant.goals, spec.index), spec.name


def test_object_colour_instruction_names_the_recoloured_bodies():
    for suite in ("object", "goal", "long"):
        for spec in suite_tasks(suite):
            variant = make_variant(spec, "object_colour")
            colours = dict(variant.look.colour_override)
            a, b = spec.objects[0], spec.objects[1]
            assert colours == {a.name: b.colour, b.name: a.colour}
            looks = {f"{colours.get(o.name, o.colour)} {o.shape}" for o in spec.objects}
            named = {o.noun for o in spec.objects if o.noun in spec.instruction}
            # every object the original names is named again, by the colour it now shows
            for obj in (a, b):
                if obj.noun in named:
                    new = f"{colours[obj.name]} {obj.shape}"
                    assert new in variant.instruction, (spec.name, variant.instruction)
                    assert new in looks
            assert variant.goals == spec.goals
    spec = get_task("goal", 0)
    assert make_variant(spec, "object_colour").instruction == "put the blue block on the plate"
    # the expert (goals on the same bodies) still solves the recoloured scene
    variant = make_variant(spec, "object_colour")
    assert _run_expert(spec, spec.goals, spec.goals, 3, look=variant.look)


def test_distractor_stays_off_the_mat_and_every_fixture():
    for suite, index in (("goal", 6), ("goal", 7), ("long", 4), ("long", 8)):
        spec = get_task(suite, index)
        variant = make_variant(spec, "distractor")
        n = len(spec.objects)
        for state in variant.init_states:
            xy = state[n * 4 : n * 4 + 2]
            assert not in_zone(xy, spec), (spec.name, xy)


def test_demo_init_states_are_disjoint_from_evaluation_states():
    for suite in SUITES:
        for spec in suite_tasks(suite):
            eval_states = make_variant(spec, None, 50, "eval").init_states
            demo_states = make_variant(spec, None, 50, "demo").init_states
            assert np.array_equal(eval_states, make_init_states(spec))
            dist = np.abs(eval_states[:, None, :] - demo_states[None, :, :]).max(-1)
            assert dist.min() > 1e-6, spec.name
    with pytest.raises(ValueError, match="init_set must be one of.*'test'"):
        make_env("goal", 0, init_set="test")


def test_success_needs_release_and_contact():
    # the expert's success step comes after it opened the gripper, with the object resting
    spec = get_task("goal", 0)
    physics = make_physics(spec)
    task = TabletopTask(spec)
    env = make_control_env(physics, task)
    task.init_state = make_init_states(spec)[0]
    env.reset()
    expert = ScriptedExpert(spec, seed=0)
    commands, held_in_air = [], 0
    for _ in range(spec.step_limit):
        action = expert.act(physics)
        commands.append(action[3])
        if env.step(action).last():
            break
        if subgoal_pose_done(physics, spec, spec.goals[0]) and not task.success(physics):
            held_in_air += 1  # the pose predicate alone would have fired here
    assert task.last_success
    assert commands[-1] == -1.0 and 1.0 in commands  # closed to carry, open at the end
    assert held_in_air > 0
    assert task.streak >= SETTLE_STEPS


# ------------------------------------------------------------------------------ datasets
def test_dataset_round_trip_resume_and_chunks(tmp_path):
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
    from torchrl_flowvla.data.tabletop_demos import write_demos

    kwargs = dict(
        suites=["goal"], tasks=[8, 6], n_per_task=3, progress=False, commit_every=1, num_workers=1
    )
    first = write_demos(tmp_path / "a", stop_after=2, **kwargs)
    assert len(first["episodes"]) == 2
    resumed = write_demos(tmp_path / "a", **kwargs)
    fresh = write_demos(tmp_path / "b", **kwargs)
    rows = lambda m: [(e["task"], e["init_index"], e["length"]) for e in m["episodes"]]  # noqa: E731
    assert rows(resumed) == rows(fresh) and len(rows(fresh)) == 6
    a, b = TabletopDemos(tmp_path / "a"), TabletopDemos(tmp_path / "b")
    assert len(a) == len(b) == resumed["committed_steps"]
    data_a, data_b = a.storage[: len(a)], b.storage[: len(b)]
    assert torch.equal(data_a["action"], data_b["action"])
    assert torch.equal(data_a["observation", "image"], data_b["observation", "image"])
    # the stored first frame is the env's own reset frame for that demo init state ...
    env, td = _reset("goal", 8, index=0, init_set="demo")
    assert torch.equal(data_a["observation", "image"][0], td["observation", "image"])
    env.close()
    # ... which is none of the evaluation states
    env, td = _reset("goal", 8, index=0)
    assert not torch.equal(data_a["observation", "image"][0], td["observation", "image"])
    env.close()
    # finalised memmaps hold exactly the committed steps (not the sum of step limits)
    action_file = tmp_path / "a" / "storage" / "action.memmap"
    assert action_file.stat().st_size == len(a) * 4 * 4
    stats = json.loads((tmp_path / "a" / "norm_stats.json").read_text())
    assert len(stats["action"]["mean"]) == 4 and len(stats["state"]["std"]) == 8
    table = json.loads((tmp_path / "a" / "expert_success.json").read_text())
    assert [r["success"] for r in table] == [3, 3]
    state = torch.get_rng_state()
    batch = a.chunk_loader(horizon=5, batch_size=16, seed=0).sample()
    assert torch.equal(torch.get_rng_state(), state)  # the loader owns its generator
    again = a.chunk_loader(horizon=5, batch_size=16, seed=0).sample()
    assert torch.equal(again["step"], batch["step"]) and torch.equal(
        again["episode"], batch["episode"]
    )
    assert batch.shape == (16,)
    validate_vla_tensordict(batch)  # canonical VLA schema, instruction included
    # sampling="steps" (default): each task's share of samples is its share of the steps
    uniform = a.chunk_loader(horizon=1, batch_size=4096, seed=1)
    drawn = torch.cat([uniform.sample()["task_id"] for _ in range(5)])
    stored = data_a["task_id"]
    for tid in (26, 28):
        share = (stored == tid).double().mean().item()
        assert abs((drawn == tid).double().mean().item() - share) < 0.02
    steps = a.chunk_loader(horizon=5, batch_size=16, seed=0, sampling="episodes").sample()
    assert steps.shape == (16,) and steps["vla_action", "chunk"].shape == (16, 5, 4)
    names = {20 + 8: "lift the blue block", 20 + 6: "push the yellow block onto the green mat"}
    assert list(batch["language_instruction"]) == [names[int(t)] for t in batch["task_id"]]
    assert batch["vla_action", "chunk"].shape == (16, 5, 4)
    assert batch["action_is_pad"].shape == (16, 5)
    for i in range(16):  # chunks are the episode's next actions, padded past its end
        ep = a.manifest["episodes"][int(batch["episode"][i])]
        step = int(batch["step"][i])
        for h in range(5):
            if step + h < ep["length"]:
                assert not batch["action_is_pad"][i, h]
                assert torch.equal(
                    batch["vla_action", "chunk"][i, h], data_a["action"][ep["start"] + step + h]
                )
            else:
                assert batch["action_is_pad"][i, h]


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    from torchrl_flowvla.data.tabletop_demos import write_demos

    path = tmp_path_factory.mktemp("demos")
    write_demos(path, suites=["goal"], tasks=[8], n_per_task=2, progress=False, num_workers=1)
    return path


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_corrupt_datasets_fail_clearly(small_dataset, tmp_path):
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
    from torchrl_flowvla.io import DatasetError

    TabletopDemos(small_dataset)  # the intact one loads
    with pytest.raises(DatasetError, match="manifest.json is missing"):
        TabletopDemos(tmp_path)
    bad = _copy(small_dataset, tmp_path / "json")
    (bad / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        TabletopDemos(bad)
    bad = _copy(small_dataset, tmp_path / "nan")
    state = np.memmap(bad / "storage" / "observation" / "state.memmap", dtype=np.float32, mode="r+")
    state[3] = np.nan
    state.flush()
    with pytest.raises(DatasetError, match="non-finite values in \\('observation', 'state'\\)"):
        TabletopDemos(bad)
    bad = _copy(small_dataset, tmp_path / "short")
    with open(bad / "storage" / "action.memmap", "r+b") as f:
        f.truncate(10)
    with pytest.raises(DatasetError, match=r"action.memmap is 10 bytes, but .*meta.json promises"):
        TabletopDemos(bad)
    bad = _copy(small_dataset, tmp_path / "episodes")
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["episodes"][1]["start"] += 1
    manifest[MANIFEST_CHECKSUM] = manifest_checksum(manifest)  # resealed: the range check
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="episode 1"):
        TabletopDemos(bad)

    def edited(name, edit, reseal=True):
        """A copy whose manifest is edited; resealed, so a structural check is what fires."""
        bad = _copy(small_dataset, tmp_path / name)
        manifest = json.loads((bad / "manifest.json").read_text())
        edit(manifest)
        if reseal:
            manifest[MANIFEST_CHECKSUM] = manifest_checksum(manifest)
        (bad / "manifest.json").write_text(json.dumps(manifest))
        return bad

    # a manifest edited after writing is refused at open time, without verify=True
    def one_letter(m):  # "lift the blue block" -> "lift the blbe block"
        tid = next(iter(m["instructions"]))
        m["instructions"][tid] = m["instructions"][tid].replace("blue", "blbe")

    def other_task(m):  # goal/8's episode relabelled as goal/9's
        m["episodes"][0]["task_id"] = task_id("goal", 9)

    with pytest.raises(DatasetError, match="does not match its checksum"):
        TabletopDemos(edited("letter", one_letter, reseal=False))
    with pytest.raises(DatasetError, match="does not match its checksum"):
        TabletopDemos(edited("task_edit", other_task, reseal=False))
    # a resealed task_id edit still disagrees with the stored task_id column
    with pytest.raises(DatasetError, match="episode 0 has task_id"):
        TabletopDemos(edited("task_resealed", other_task))
    # a manifest from before checksums is refused with the fix, and seal=PATH fixes it
    unsealed = edited("unsealed", lambda m: m.pop(MANIFEST_CHECKSUM), reseal=False)
    with pytest.raises(DatasetError, match="seal="):
        TabletopDemos(unsealed)
    seal_manifest(unsealed)
    assert (
        TabletopDemos(unsealed).manifest["episodes"]
        == TabletopDemos(small_dataset).manifest["episodes"]
    )

    bad = _copy(small_dataset, tmp_path / "utf8")
    (bad / "manifest.json").write_bytes(b'{"config": "\xff\xfe"}')
    with pytest.raises(DatasetError, match="not valid UTF-8"):
        TabletopDemos(bad)
    with pytest.raises(DatasetError, match="'episodes' is None, not a list"):
        TabletopDemos(edited("null", lambda m: m.update(episodes=None)))
    with pytest.raises(DatasetError, match="'committed_steps' is 'x'"):
        TabletopDemos(edited("steps", lambda m: m.update(committed_steps="x")))
    with pytest.raises(DatasetError, match=r"episodes\[0\].length is '7'"):
        TabletopDemos(edited("length", lambda m: m["episodes"][0].update(length="7")))
    # a stored task_id the manifest does not know is refused at open time, not in sample()
    bad = _copy(small_dataset, tmp_path / "task_id")
    tid = np.memmap(bad / "storage" / "task_id.memmap", dtype=np.int64, mode="r+")
    tid[2] = 99
    tid.flush()
    with pytest.raises(DatasetError, match=r"stored task_id \[99\]"):
        TabletopDemos(bad)
    # a flipped byte in an image passes the structural checks but not verify=True
    bad = _copy(small_dataset, tmp_path / "flip")
    image = np.memmap(bad / "storage" / "observation" / "image.memmap", dtype=np.uint8, mode="r+")
    image[1000] ^= 0xFF
    image.flush()
    TabletopDemos(bad)
    with pytest.raises(DatasetError, match="do not match their checksum"):
        TabletopDemos(bad, verify=True)
    TabletopDemos(small_dataset, verify=True)


def test_writer_refuses_another_config(small_dataset):
    from torchrl_flowvla.data.tabletop_demos import write_demos
    from torchrl_flowvla.io import DatasetError

    with pytest.raises(DatasetError, match="another config"):
        write_demos(small_dataset, suites=["goal"], tasks=[8], n_per_task=3, progress=False)


def test_torchrl_vla_policy_runs_unchanged():
    # TorchRL's own LiberoEnv-schema policy, with chunked execution, on a batched env
    from torchrl.envs import InitTracker, TransformedEnv
    from torchrl.modules import MultiStepActorWrapper
    from torchrl.modules.vla import TinyVLA

    torch.manual_seed(0)
    actor = MultiStepActorWrapper(TinyVLA(action_dim=4, chunk_size=4), n_steps=4, replan_interval=2)
    env = TransformedEnv(
        SerialEnv(2, [partial(make_env, "goal", 0), partial(make_env, "object", 3)]),
        InitTracker(),
    )
    r, steps = 2, 5
    rollout = env.rollout(steps, policy=actor)
    assert rollout["action"].shape == (2, steps, 4)
    chunks = rollout["vla_action", "chunk"]
    assert chunks.shape == (2, steps, 4, 4)
    counter = rollout["counter"].reshape(2, steps)
    # a replan every r steps: the counter runs 1..r, and the chunk only changes on a replan
    assert (counter == torch.arange(steps) % r + 1).all()
    for k in range(1, steps):
        same = torch.equal(chunks[:, k], chunks[:, k - 1])
        assert same == (k % r != 0), f"step {k}: chunk changed={not same}"
    # the executed actions are the chunk's actions, in order
    for k in range(steps):
        assert torch.equal(rollout["action"][:, k], chunks[:, k, k % r])
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize(
    "suite,version", [(s, 2) for s in SUITES] + [("object", 1)]
)  # versions 1 and 2 differ in the object suite only
def test_expert_succeeds_on_every_init_state(suite, version):
    # the >= 98% claim of docs/tabletop_expert_success.md, physics only (~30 s a suite)
    for spec in suite_tasks(suite, version):
        seed_of = partial(expert_episode_seed, spec.suite, spec.index)  # the writer's seeds
        wins = sum(_expert_episodes(spec, range(50), seed_of))
        assert wins >= 49, f"{spec.name}: expert {wins}/50"


def test_split_episodes_keeps_only_the_asked_tasks(small_dataset):
    from torchrl_flowvla.data.chunk_loader import split_episodes
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
    from torchrl_flowvla.io import DatasetError

    demos = TabletopDemos(small_dataset)
    train, held = split_episodes(demos, 0.5, tasks=[("goal", 8)])
    assert len(train) == 1 and len(held) == 1 and not set(train) & set(held)
    with pytest.raises(DatasetError, match="no episodes of the tasks"):
        split_episodes(demos, 0.5, tasks=[("goal", 7)])


def test_release_render_context_lets_another_thread_render_the_same_frame():
    """A Ray actor builds its env on one thread and steps it on another: with the context
    released after each frame, the other thread renders exactly what this one does."""
    import threading

    env = TabletopEnv("goal", 0, init_state_mode="fixed", release_render_context=True)
    env.reset()
    here = env.render("agentview").copy()
    there = {}
    worker = threading.Thread(target=lambda: there.setdefault("frame", env.render("agentview")))
    worker.start()
    worker.join()
    assert np.array_equal(there["frame"], here)
    assert np.array_equal(env.render("agentview"), here)


def test_writing_demos_leaves_the_callers_thread_count(tmp_path):
    """torchrl's MultiSyncCollector resets the process's torch threads at shutdown (to the
    count at torchrl's import); the writer restores the caller's, so a recipe run with
    threads=1 that writes its demos first does not train on two OpenMP threads."""
    import torchrl

    from torchrl_flowvla.data.tabletop_demos import write_demos

    before = torch.get_num_threads()
    target = 1 if torchrl._THREAD_POOL_INIT != 1 else 2  # differs from what torchrl restores
    torch.set_num_threads(target)
    try:
        write_demos(tmp_path / "d", suites=["goal"], tasks=[8], n_per_task=2, progress=False,
                    num_workers=2)  # fmt: skip
        assert torch.get_num_threads() == target
    finally:
        torch.set_num_threads(before)


def test_dart_demos_store_the_clean_expert_action_and_are_seeded(small_dataset, tmp_path):
    """DART (expert-corrected demos): the executed action carries seeded noise, the stored
    label is the expert's clean action for the perturbed state; the config records it, a
    rerun writes the same data, and plain demos are unchanged (the fixture's)."""
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
    from torchrl_flowvla.data.tabletop_demos import write_demos

    kw = dict(suites=["goal"], tasks=[8], n_per_task=2, progress=False, num_workers=1)
    write_demos(tmp_path / "a", dart_noise=0.2, **kw)
    write_demos(tmp_path / "b", dart_noise=0.2, **kw)
    a, b, plain = (
        TabletopDemos(tmp_path / "a"),
        TabletopDemos(tmp_path / "b"),
        TabletopDemos(small_dataset),
    )
    assert (
        a.manifest["config"]["dart_noise"] == 0.2 and "dart_noise" not in plain.manifest["config"]
    )
    sa, sb, sp = a.storage[: len(a)], b.storage[: len(b)], plain.storage[: len(plain)]
    for key in sa.keys(True, True):
        assert torch.equal(sa.get(key), sb.get(key)), key  # seeded: the same data twice
    # the same init state, then the noise moves the trajectory off the plain one
    assert torch.equal(sa["observation", "state"][0], sp["observation", "state"][0])
    n = min(len(a.manifest["episodes"][0:1]) and a.manifest["episodes"][0]["length"],
            plain.manifest["episodes"][0]["length"])  # fmt: skip
    assert not torch.allclose(sa["observation", "state"][:n], sp["observation", "state"][:n])
    assert sa["action"].abs().max() <= 1.0
    with pytest.raises(ValueError, match="dart_noise must be a number in \\[0, 1\\), got 2"):
        write_demos(tmp_path / "c", dart_noise=2, **kw)


def test_the_demo_writer_cli_takes_key_value_options(tmp_path, capsys):
    """``python -m torchrl_flowvla.data.tabletop_demos out=DIR ...``: the package's one
    dialect; an unknown option or a bad task list is refused before anything is written."""
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
    from torchrl_flowvla.write_demos import main

    with pytest.raises(SystemExit, match=r"unknown option\(s\) \['--out'\]"):
        main(["--out=x"])
    with pytest.raises(SystemExit, match="tasks must be a list, a range"):
        main([f"out={tmp_path / 'bad'}", "tasks=one"])
    with pytest.raises(SystemExit, match="out=DIR is required"):
        main(["n=2"])
    assert not (tmp_path / "bad").exists()
    main([f"out={tmp_path / 'd'}", "suites=goal", "tasks=[6]", "n=1", "workers=1"])
    demos = TabletopDemos(tmp_path / "d")
    assert [(r["suite"], r["task"]) for r in demos.manifest["episodes"]] == [("goal", 6)]
    assert "1 episodes" in capsys.readouterr().out


@pytest.mark.parametrize(
    "version, needle",
    [(1, "write it anew"), (7, "newer torchrl_flowvla"), ("2", "format_version '2'")],
)
def test_a_dataset_of_another_format_is_told_its_version_not_to_seal(
    small_dataset, tmp_path, version, needle
):
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
    from torchrl_flowvla.data.tabletop_demos import write_demos
    from torchrl_flowvla.io import DatasetError

    bad = _copy(small_dataset, tmp_path / "other")
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["config"]["format_version"] = version
    del manifest[MANIFEST_CHECKSUM]  # another format's writer: none of this format's checksum
    (bad / "manifest.json").write_text(json.dumps(manifest))
    for read in (lambda: TabletopDemos(bad), lambda: seal_manifest(bad)):
        with pytest.raises(DatasetError, match=f"format_version {version!r} dataset") as err:
            read()
        assert needle in str(err.value) and "seal it" not in str(err.value)
    with pytest.raises(DatasetError, match="this package reads format 2"):
        write_demos(bad, suites=["goal"], tasks=[8], n_per_task=2, progress=False)
