"""The closed-loop evaluator: jobs and init states, paired noise, JSONL rows and resume,
worker-count independence, crash reports, the CLI, the tables, and bad input refused
before any episode runs."""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os

import pytest
import torch
from torchrl.envs import MultiAction, TransformedEnv

from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.envs import TabletopEnv, get_task
from torchrl_flowvla.envs.jobs import EpisodeQueue
from torchrl_flowvla.evaluation.actors import (
    EXECUTED_KEY,
    EpisodeNoise,
    ExecuteActions,
    PolledParallelEnv,
    make_eval_actor,
    make_eval_env,
)
from torchrl_flowvla.evaluation.closed_loop import Evaluator
from torchrl_flowvla.evaluation.config import EvalConfig, EvaluationError
from torchrl_flowvla.evaluation.tables import paired_comparison, paired_table, schedule_table
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy, SchemaError

TASKS = [("goal", 0), ("goal", 1), ("spatial", 3)]
VOCAB = WordTokenizer.build_vocab([get_task(s, t).instruction for s, t in TASKS])
SMALL = dict(
    d_model=16, depth=1, heads=2, mlp_dim=32, encoder_width=4, tokens_per_camera=4, vocab=VOCAB
)


def tiny_policy(**kwargs) -> FlowVLAPolicy:
    torch.manual_seed(0)
    return FlowVLAPolicy(FlowVLAConfig(**{**SMALL, **kwargs}))


def quick_config(**kwargs) -> EvalConfig:
    fields = dict(suites=["goal"], tasks=[0, 1], init_states=2, fs=[1, 2], replan=5, max_steps=12)
    return EvalConfig(**{**fields, **kwargs})


def read_rows(path):
    if not (path / "episodes.jsonl").exists():
        return []
    return [json.loads(line) for line in (path / "episodes.jsonl").read_text().splitlines()]


# -- the queue and the env's job mode --------------------------------------------------------------
def _claim_all(root, out):
    queue = EpisodeQueue(root)
    got = []
    while (claimed := queue.claim()) is not None:
        got.append(claimed[0])
    out.put(got)


def test_queue_hands_each_job_to_exactly_one_process(tmp_path):
    jobs = [("goal", t, i) for t in range(10) for i in range(20)]
    EpisodeQueue(tmp_path, jobs)
    ctx = mp.get_context("fork")
    out = ctx.Queue()
    procs = [ctx.Process(target=_claim_all, args=(tmp_path, out)) for _ in range(3)]
    for p in procs:
        p.start()
    claimed = [out.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    flat = sorted(i for got in claimed for i in got)
    assert flat == list(range(len(jobs)))  # every job once, none twice


def test_env_runs_its_jobs_in_order_then_idles(tmp_path):
    queue = EpisodeQueue(tmp_path, [("goal", 0, 3), ("spatial", 3, 7)])
    env = TabletopEnv(jobs=queue)
    first = env.reset()
    assert first["episode", "job"].item() == 0 and first["episode", "init_index"].item() == 3
    fixed = TabletopEnv("goal", 0, init_state_mode="fixed", init_state_index=3).reset()
    assert torch.equal(first["observation", "image"], fixed["observation", "image"])
    second = env.reset()
    assert second["episode", "task_id"].item() == 3  # spatial is suite 0: task id = task
    assert second["language_instruction"] == get_task("spatial", 3).instruction
    fixed = TabletopEnv("spatial", 3, init_state_mode="fixed", init_state_index=7).reset()
    assert torch.equal(second["observation", "image"], fixed["observation", "image"])
    idle = env.reset()
    assert idle["episode", "job"].item() == -1
    idle["action"] = torch.zeros(4)
    step = env.step(idle)["next"]
    assert step["done"].item() and not step["success"].item()  # truncates at once
    env.close()


def test_episode_noise_depends_on_the_episode_and_step_only():
    noise = EpisodeNoise(4, 8, seed=3)
    from tensordict import TensorDict

    def draw(task_ids, inits, steps):
        td = TensorDict(
            {
                "episode": {
                    "task_id": torch.tensor(task_ids)[:, None],
                    "init_index": torch.tensor(inits)[:, None],
                },
                "step_count": torch.tensor(steps)[:, None],
            },
            batch_size=[len(task_ids)],
        )
        return noise(td)["flow", "x0"]

    batch = draw([20, 21, 20], [0, 0, 1], [0, 10, 0])
    alone = draw([21], [0], [10])
    assert batch.shape == (3, 4, 8)
    assert torch.equal(batch[1], alone[0])  # same episode and step: the same draw in any batch
    assert not torch.equal(batch[0], batch[2])  # another init state: another draw
    assert not torch.equal(draw([20], [0], [10])[0], batch[0])  # another step: another draw
    noise.seed = 4
    assert not torch.equal(draw([20], [0], [0])[0], batch[0])  # another seed: another draw


def test_episode_noise_scale_multiplies_the_paired_draw():
    from tensordict import TensorDict

    td = TensorDict(
        {
            "episode": {"task_id": torch.tensor([[3]]), "init_index": torch.tensor([[1]])},
            "step_count": torch.tensor([[10]]),
        },
        batch_size=[1],
    )
    base = EpisodeNoise(4, 8, seed=3)(td.clone())["flow", "x0"]
    for scale in (0.0, 0.5):
        scaled = EpisodeNoise(4, 8, seed=3, scale=scale)(td.clone())["flow", "x0"]
        assert torch.equal(scaled, base * scale)


def test_a_cell_names_its_noise_scale_only_off_1(tmp_path):
    assert "noise_scale" not in quick_config().identity()  # every committed cell's key
    assert quick_config(noise_scale=0.5).identity() == {
        **quick_config().identity(),
        "noise_scale": 0.5,
    }
    policy = tiny_policy()
    config = quick_config(tasks=[0], init_states=1, fs=[1], noise_scale=0.0, max_steps=6)
    rows = Evaluator(policy, config, tmp_path, label={"schedule": "uniform"}).run()
    assert [r["noise_scale"] for r in rows] == [0.0]
    again = Evaluator(
        policy,
        quick_config(tasks=[0], init_states=1, fs=[1], noise_scale=0.0, max_steps=6, seed=7),
        tmp_path / "seed7",
        label={"schedule": "uniform"},
    ).run()
    assert again[0]["final_state"] == rows[0]["final_state"]  # at 0 the noise seed is moot


# -- running, resuming, reports -------------------------------------------------------------
@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    policy = tiny_policy()
    rows = Evaluator(policy, quick_config(videos=1), out, label={"schedule": "uniform"}).run()
    return policy, out, rows


def test_every_job_runs_once_per_fs_with_its_row(evaluated):
    policy, out, rows = evaluated
    assert [(r["fs"], r["task"], r["init_index"]) for r in rows] == [
        (fs, t, i) for fs in (1, 2) for t in (0, 1) for i in (0, 1)
    ]
    for r in rows:
        assert r["suite"] == "goal" and r["r"] == 5 and r["H"] == policy.config.H
        assert r["schedule"] == "uniform" and r["seed"] == 0
        assert r["steps"] == 12 and r["success"] is False  # an untrained policy, 12-step limit
        assert r["wall_s"] > 0 and len(r["final_state"]) == 8
    assert len(list((out / "videos").glob("*.mp4"))) == 4  # first init of each task, per fs
    assert policy.fs == policy.config.fs


def test_fs_is_a_per_call_argument_never_written_on_the_policy(tmp_path, monkeypatch):
    """Each pass asks the policy for its fs through the call (``StepsQuery``), and the
    policy's ``fs`` is read-only: an evaluation cannot leave its choice behind."""
    policy = tiny_policy()
    with pytest.raises(AttributeError):
        policy.fs = 3
    seen = []
    forward = FlowVLAPolicy.forward

    def spy(self, td, **kwargs):
        seen.append(kwargs.get("fs"))
        return forward(self, td, **kwargs)

    monkeypatch.setattr(FlowVLAPolicy, "forward", spy)
    Evaluator(policy, quick_config(fs=[2, 1], tasks=[0], init_states=1), tmp_path).run()
    assert seen and set(seen) == {1, 2} and seen == sorted(seen, reverse=True)  # fs=2 first
    assert policy.fs == policy.config.fs


def test_a_killed_evaluation_resumes_only_the_missing_episodes(evaluated, tmp_path):
    policy, out, rows = evaluated
    lines = (out / "episodes.jsonl").read_text().splitlines()
    (tmp_path / "episodes.jsonl").write_text("\n".join(lines[:3]) + '\n{"suite": "go')  # torn
    (tmp_path / "eval_config.json").write_text((out / "eval_config.json").read_text())
    again = Evaluator(policy, quick_config(videos=1), tmp_path, label={"schedule": "uniform"})
    assert len(again.finished()) == 3
    resumed = again.run()
    assert [(r["fs"], r["task"], r["init_index"]) for r in resumed] == [
        (r["fs"], r["task"], r["init_index"]) for r in rows
    ]
    assert [r["final_state"] for r in resumed] == [r["final_state"] for r in rows]  # same seeds


@pytest.mark.parametrize("backend", ["collector", "batched"])
def test_results_do_not_depend_on_the_worker_count(evaluated, tmp_path, backend):
    """Two workers, through either backend, run the same episodes as one: same steps, and
    the same end state up to float rounding (batched queries)."""
    policy, out, rows = evaluated
    two = Evaluator(
        policy, quick_config(workers=2), tmp_path, label={"schedule": "uniform"}, backend=backend
    ).run()
    assert [(r["fs"], r["task"], r["init_index"], r["steps"]) for r in two] == [
        (r["fs"], r["task"], r["init_index"], r["steps"]) for r in rows
    ]
    for a, b in zip(two, rows, strict=True):
        assert a["final_state"] == pytest.approx(b["final_state"], abs=1e-3)
    assert not list(tmp_path.glob("videos/*.mp4"))  # videos=0: none recorded


def _rows_and_videos(evaluator, out_dir) -> tuple[list, dict]:
    """An evaluation's rows (without their wall time) and its videos' bytes by name."""
    rows = [{k: v for k, v in r.items() if k != "wall_s"} for r in evaluator.run()]
    videos = {v.name: v.read_bytes() for v in sorted((out_dir / "videos").glob("*.mp4"))}
    return rows, videos


@pytest.mark.parametrize("backend", ["collector", "batched"])
@pytest.mark.parametrize("option", ["skip_renders", "chunk_steps"])
def test_the_speed_options_change_no_episode(evaluated, tmp_path, backend, option):
    """Each speed option, on by default, gives the rows (steps and end states exactly) and
    the videos of an evaluation without it. ``skip_renders`` renders the cameras only on
    query steps (and every step of a video episode); ``chunk_steps`` executes each query's
    ``r`` actions in one TorchRL step (``MultiAction``; video episodes one action a step).
    replan=5 and max_steps=12: the step limit truncates an episode 2 actions into a chunk.
    (Episodes that succeed inside a chunk: the 40-task cells of benchmarks/README.md.)"""
    policy, _, _ = evaluated
    out = {}
    for on in (True, False):
        d = tmp_path / f"{option}_{on}"
        ev = Evaluator(policy, quick_config(videos=1, replan=5), d, backend=backend,
                       **{option: on})  # fmt: skip
        attribute = "render_every" if option == "skip_renders" else "chunked"
        assert getattr(ev, attribute) == (5 if on else None)
        out[on] = _rows_and_videos(ev, d)
    assert out[True][0] == out[False][0]
    assert {r["steps"] for r in out[True][0]} == {12}
    assert len(out[True][1]) == 4 and out[True][1] == out[False][1]


def test_execute_actions_runs_a_chunk_and_stops_at_the_episode_end():
    """:class:`ExecuteActions` steps the env once per row of the chunk, counts them, and
    stops where the episode ends (here the step limit, 7, inside the second chunk of 5)."""
    env = TransformedEnv(TabletopEnv("goal", 0, max_steps=7, step_count=True), ExecuteActions(5))
    assert env.full_action_spec[EXECUTED_KEY].shape == (5, 4)
    plain = TabletopEnv("goal", 0, max_steps=7)
    actions = torch.rand(10, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    td, ref = env.reset(), plain.reset()
    assert td["step_count"].item() == 0
    for k in range(7):
        ref = plain.step(ref.set("action", actions[k]))["next"]
    td = env.step(td.set(EXECUTED_KEY, actions[:5]))["next"]
    assert td["step_count"].item() == 5 and not td["done"].item()
    td = env.step(td.set(EXECUTED_KEY, actions[5:]))["next"]
    assert td["step_count"].item() == 7 and td["truncated"].item() and td["done"].item()
    assert torch.equal(td["observation", "state"], ref["observation", "state"])
    with pytest.raises(ValueError, match="n must be an int >= 1, got 0"):
        ExecuteActions(0)
    H = tiny_policy().config.H
    with pytest.raises(ValueError, match=rf"replan_steps must be in \[1, H={H}\], got {H + 1}"):
        make_eval_actor(tiny_policy(), H + 1, chunked=True)


class _TorchRLLoop(ExecuteActions):
    """:class:`ExecuteActions` through ``MultiAction``'s own loop (``parent.step`` and
    ``step_mdp`` per action), to check the direct loop against."""

    _inv_call = MultiAction._inv_call


def _leaves(td) -> dict:
    return {k: td.get(k) for k in td.keys(True, True, is_leaf=lambda c: not hasattr(c, "keys"))}


def _both_loops(actions, n: int = 5, **env_kwargs) -> dict:
    """Steps one env per loop (the direct one, TorchRL's) with ``actions`` in chunks of
    ``n`` until the episode ends, asserting each step's tensordicts equal; the last ``next``."""
    envs = [
        TransformedEnv(TabletopEnv("goal", 0, step_count=True, **env_kwargs), t(n))
        for t in (ExecuteActions, _TorchRLLoop)
    ]
    tds = [env.reset() for env in envs]
    for k in range(len(actions) // n):
        outs = [env.step(td.set(EXECUTED_KEY, actions[n * k : n * k + n])) for env, td in
                zip(envs, tds, strict=True)]  # fmt: skip
        direct, loop = (_leaves(o) for o in outs)
        assert direct.keys() == loop.keys()
        for key, value in loop.items():
            other = direct[key]
            same = torch.equal(other, value) if torch.is_tensor(value) else other == value
            assert same, (k, key, other, value)
        if outs[1]["next", "done"].item():
            return outs[0]["next"]
        tds = [env.step_mdp(o) for env, o in zip(envs, outs, strict=True)]
    raise AssertionError("the episode did not end")


@pytest.mark.parametrize("max_steps", [7, 10, 12])
def test_the_direct_chunk_loop_gives_torchrl_loops_tensordicts(max_steps):
    """The evaluator's direct loop (:meth:`ExecuteActions._execute_direct`) and TorchRL's
    ``MultiAction`` loop return the same steps, entry for entry, over an episode that hits
    its step limit inside a chunk (7, 12) or on a chunk's last action (10)."""
    actions = torch.rand(15, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    last = _both_loops(actions, max_steps=max_steps)
    assert last["step_count"].item() == max_steps and last["truncated"].item()


@pytest.mark.parametrize("n", [5, 3])
def test_the_direct_chunk_loop_reports_a_success(n):
    """The expert's actions replayed in chunks of ``n``: the episode succeeds at step 87,
    on the 2nd action of a chunk of 5 and on the last of a chunk of 3, and both loops
    report it, reward 1 included."""
    expert = TabletopEnv("goal", 0, expert=True)
    td, actions = expert.reset(), []
    while not td["done"].item():
        actions.append(td["expert", "action"])
        td = expert.step(td.set("action", actions[-1]))["next"]
    assert td["success"].item() and len(actions) == 87
    last = _both_loops(torch.stack(actions + [torch.zeros(4)] * 3), n)
    assert last["step_count"].item() == 87
    assert last["reward"].item() == 1.0 and last["terminated"].item()


def _dying_env():
    env = TabletopEnv("goal", 0)
    env._step = lambda td: os._exit(3)  # the worker dies inside its step
    return env


def test_the_polled_worker_pool_reports_a_dead_worker():
    """:class:`PolledParallelEnv` sleeps between looks at its workers' done flags instead of
    spinning, and still stops with a clear error when a worker dies inside a step."""
    env = PolledParallelEnv(2, _dying_env, mp_start_method="spawn")
    try:
        td = env.reset()
        env.BATCHED_PIPE_TIMEOUT = 30.0  # without the health check: a timeout, not this error
        with pytest.raises(RuntimeError, match=r"worker \d dead"):
            env.step_and_maybe_reset(td.set("action", torch.zeros(2, 4)))
    finally:
        for worker in env._workers:  # whatever happened, no worker outlives the test
            with contextlib.suppress(ValueError):  # closed by the pool's own shutdown
                worker.kill()


def test_the_env_renders_only_every_render_every_steps():
    """Frames are drawn on reset and after every ``render_every``-th step and repeated in
    between; the physics and the state do not see the difference."""
    every, plain = TabletopEnv("goal", 0, render_every=3), TabletopEnv("goal", 0)
    calls = []
    render = every.render
    every.render = lambda camera: calls.append(camera) or render(camera)
    a, b = every.reset(), plain.reset()
    actions = torch.rand(7, *every.action_spec.shape, generator=torch.Generator().manual_seed(0))
    frames = []
    for k in range(7):
        assert torch.equal(a["observation", "state"], b["observation", "state"])
        frames.append(a["observation", "image"])
        if k % 3 == 0:
            assert torch.equal(a["observation", "image"], b["observation", "image"])
            assert torch.equal(a["observation", "wrist_image"], b["observation", "wrist_image"])
        else:
            assert torch.equal(a["observation", "image"], frames[k - 1])
        a = every.step(a.set("action", actions[k] * 2 - 1))["next"]
        b = plain.step(b.set("action", actions[k] * 2 - 1))["next"]
    assert len(calls) == 2 * 3  # steps 0, 3 and 6, two cameras each
    with pytest.raises(ValueError, match="render_every must be None or an int >= 1, got 0"):
        TabletopEnv("goal", 0, render_every=0)


def _crashing_env(queue, **kwargs):
    env = make_eval_env(queue, **kwargs)
    step = env._step

    def crash(td):
        if env._job == 2:
            raise RuntimeError("simulated worker failure")
        return step(td)

    env._step = crash
    return env


def test_a_crash_names_its_job_and_keeps_finished_episodes(tmp_path):
    config = quick_config(fs=[1])
    evaluator = Evaluator(
        tiny_policy(), config, tmp_path, env_factory=_crashing_env, progress=False
    )
    with pytest.raises(EvaluationError, match=r"\('goal', 1, 0\).*2 finished episodes.*resume"):
        evaluator.run()
    assert len(read_rows(tmp_path)) == 2


def test_a_collector_worker_crash_is_reported_and_resumable(tmp_path):
    config = quick_config(fs=[1], workers=2)
    evaluator = Evaluator(
        tiny_policy(), config, tmp_path, env_factory=_crashing_env, progress=False
    )
    assert evaluator.backend == "collector"
    with pytest.raises(
        EvaluationError, match=r"failed.*while running jobs \[.*\('goal', 1, 0\).*resume"
    ):
        evaluator.run()
    kept = read_rows(tmp_path)
    assert len(kept) < 4
    assert ("goal", 1, 0) not in {(r["suite"], r["task"], r["init_index"]) for r in kept}
    rows = Evaluator(tiny_policy(), config, tmp_path, progress=False).run()  # a healthy env
    assert len(rows) == 4


def test_cli_writes_rows_summary_and_figure(tmp_path):
    from torchrl_flowvla.evaluate import main

    policy = tiny_policy()
    policy.save(tmp_path / "policy.pt")
    out = tmp_path / "eval"
    rows = main(
        [
            f"checkpoint={tmp_path / 'policy.pt'}",
            "suites=[goal]",
            "tasks=[0]",
            "init_states=2",
            "fs=[1,3]",
            "replan=5",
            "max_steps=8",
            f"out_dir={out}",
        ]
    )
    assert len(rows) == 4 and len(read_rows(out)) == 4
    summary = (out / "summary.md").read_text()
    assert "Paired: fs=1 against fs=3" in summary and "McNemar p" in summary
    assert (out / "figure_success.png").stat().st_size > 0
    results = json.loads((out / "results.json").read_text())
    assert {(r["fs"], r["suite"]) for r in results} == {
        (1, "goal"),
        (3, "goal"),
        (1, "all"),
        (3, "all"),
    }


# -- bad input, before any episode ------------------------------------------------------------
@pytest.mark.parametrize(
    "fields, match",
    [
        (dict(suites=["gaol"]), "unknown suite 'gaol'"),
        (dict(tasks=[10]), "task must be an int in"),
        (dict(fs=[0]), "fs must be an integer >= 1, got 0"),
        (dict(fs=[1, 1]), "fs lists a value twice"),
        (dict(init_indices=[3, 50]), r"init indices must be integers in \[0, 50\), got 50"),
        (dict(init_states=51), "exceeds the 50 seeded init states"),
        (dict(workers=0), "workers must be an integer >= 1"),
        (dict(suites=["goal", "libero_goal"]), "mixes tabletop and LIBERO suites"),
        (dict(suites=["libero_goal"], tasks=[12]), r"libero_goal has tasks 0..9, got task 12"),
        (dict(suites=["libero_nope"]), "unknown suite 'libero_nope'"),
        (dict(noise_scale=-1.0), "noise_scale must be a finite number >= 0, got -1.0"),
        (dict(suite_version=3), r"suite_version must be one of \(1, 2\), got 3"),
    ],
)
def test_bad_config_is_refused(fields, match):
    with pytest.raises(ValueError, match=match):
        quick_config(**fields)


def test_unknown_backend_is_refused(tmp_path):
    with pytest.raises(ValueError, match="backend must be auto, collector, batched or ray"):
        Evaluator(tiny_policy(), quick_config(), tmp_path, backend="slurm")


def test_replan_longer_than_the_horizon_is_refused(tmp_path):
    with pytest.raises(ValueError, match="replan=11 exceeds the policy's horizon H=10"):
        Evaluator(tiny_policy(), quick_config(replan=11), tmp_path)
    assert not (tmp_path / "episodes.jsonl").exists()


def test_a_policy_for_another_action_width_is_refused(tmp_path):
    with pytest.raises(SchemaError, match="action_dim=7"):
        Evaluator(tiny_policy(action_dim=7), quick_config(), tmp_path)


def _no_wrist_env(queue, **kwargs):
    return make_eval_env(queue, **{**kwargs, "wrist": False})


def test_a_policy_for_another_camera_set_is_refused(tmp_path):
    with pytest.raises(SchemaError, match="wrist_image"):
        Evaluator(tiny_policy(), quick_config(), tmp_path, env_factory=_no_wrist_env)


def test_an_out_dir_of_another_evaluation_is_refused_unless_overwrite(evaluated, tmp_path):
    policy, out, _ = evaluated
    (tmp_path / "eval_config.json").write_text((out / "eval_config.json").read_text())
    (tmp_path / "episodes.jsonl").write_text((out / "episodes.jsonl").read_text())
    with pytest.raises(ValueError, match=r"different evaluation \(differing: \['fs'\]\)"):
        Evaluator(policy, quick_config(fs=[1, 3]), tmp_path, label={"schedule": "uniform"})
    Evaluator(
        policy, quick_config(fs=[1, 3]), tmp_path, label={"schedule": "uniform"}, overwrite=True
    )
    assert not (tmp_path / "episodes.jsonl").exists()  # the old rows are gone


# -- tables --------------------------------------------------------------------------------------
def _rows(fs, outcomes, suite="goal"):
    return [
        {
            "suite": suite,
            "task": k % 10,
            "init_index": k // 10,
            "seed": 0,
            "fs": fs,
            "r": 10,
            "H": 10,
            "schedule": "shift(4)",
            "success": bool(s),
        }
        for k, s in enumerate(outcomes)
    ]


def test_paired_comparison_counts_discordant_episodes():
    one = _rows(1, [1] * 12 + [0] * 8)  # 12/20
    ten = _rows(10, [1] * 5 + [0] * 7 + [1] * 1 + [0] * 7)  # 6/20; 7 only fs=1, 1 only fs=10
    c = paired_comparison(ten, one)
    assert (c["n"], c["b01"], c["b10"]) == (20, 7, 1)
    assert c["p_value"] == pytest.approx(2 * (1 + 8) / 2**8)  # exact binomial, k=1 of 8
    assert c["diff"] == pytest.approx(0.3)
    text = paired_table(one + ten, 1, 10)
    assert "| shift(4) | goal | 20 | 60.0 | 30.0 | 7 | 1 | +30.0" in text
    table = schedule_table(one + ten)
    assert "| shift(4) | 1 | 60.0 ± 19.7 |" in table  # Wilson 95%: (0.387, 0.781)
