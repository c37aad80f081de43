"""The vla-eval model server, driven end to end by vla-eval's own client (``Connection``)
over localhost: HELLO specs, chunk buffering of ``replan`` actions, batched sessions, and
error replies."""

from __future__ import annotations

import anyio
import numpy as np
import pytest
import torch
from anyio.from_thread import start_blocking_portal
from tensordict import NonTensorData, TensorDict

from torchrl_flowvla.components.keys import NOISE
from torchrl_flowvla.envs import suite_tasks
from torchrl_flowvla.policies import FlowVLAPolicy

pytest.importorskip("vla_eval")
from vla_eval.connection import Connection  # noqa: E402
from vla_eval.model_servers.serve import serve_async  # noqa: E402

from torchrl_flowvla.integrations.vla_eval import FlowVLAModelServer  # noqa: E402

INSTRUCTIONS = [s.instruction for s in suite_tasks("goal")]
S, H, D, R = 32, 6, 8, 4


@pytest.fixture(scope="module")
def policy(served_policy):
    return served_policy


def observation(seed):
    rng = np.random.default_rng(seed)
    return {
        "images": {
            "agentview": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
        },
        "task_description": INSTRUCTIONS[seed % len(INSTRUCTIONS)],
        "states": rng.standard_normal(8),
        "noise": rng.standard_normal((H, D)).astype(np.float32),
    }


def in_process(policy, obs, fs=1):
    chw = lambda a: torch.from_numpy(a).permute(2, 0, 1).contiguous()  # noqa: E731
    td = TensorDict(
        {
            "observation": {
                "image": chw(obs["images"]["agentview"]),
                "wrist_image": chw(obs["images"]["wrist"]),
                "state": torch.tensor(obs["states"], dtype=torch.float32),
            },
            "language_instruction": NonTensorData(obs["task_description"]),
        },
        [],
    )
    td.set(NOISE, torch.from_numpy(obs["noise"]))
    return policy(td, fs=fs).get(("vla_action", "chunk")).numpy()


@pytest.fixture
def serve():
    """Starts a FlowVLAModelServer with vla-eval's serve_async on a free port."""
    with start_blocking_portal() as portal:
        futures = []

        def start(server):
            future, port = portal.start_task(serve_async, server, "127.0.0.1", 0)
            futures.append(future)
            return f"ws://127.0.0.1:{port}"

        yield start
        for future in futures:
            future.cancel()


def test_an_episode_through_vla_eval_buffers_replan_actions_of_each_chunk(policy, serve):
    url = serve(FlowVLAModelServer(policy=policy, fs=1, replan=R))
    obs = [observation(i) for i in range(3)]

    async def episode():
        async with Connection(url, max_retries=2) as conn:
            info = conn.server_info
            await conn.start_episode({"task": "t"})
            actions = [np.asarray((await conn.act(o))["actions"]) for o in obs * 3]
            await conn.end_episode({"success": False})
            return info, actions

    info, actions = anyio.run(episode)
    assert info["model_server"] == "FlowVLAModelServer"
    assert info["observation_params"] == {"send_wrist_image": True, "send_state": True}
    assert set(info["observation_spec"]) == {"agentview", "wrist", "language", "state"}
    assert info["observation_spec"]["state"]["format"] == "eef_pos3_axisangle3_gripper2"
    # queries happen at steps 0, R, 2R: each answers with the first R actions of its chunk
    for start in range(0, len(actions), R):
        chunk = in_process(policy, (obs * 3)[start])
        for k in range(min(R, len(actions) - start)):
            np.testing.assert_allclose(actions[start + k], chunk[k], rtol=0, atol=1e-6)


def test_concurrent_sessions_through_the_batched_dispatch(policy, serve):
    server = FlowVLAModelServer(policy=policy, fs=10, replan=1, max_batch_size=2, max_wait_time=0.5)
    url = serve(server)

    async def session(o, out, i):
        async with Connection(url, max_retries=2) as conn:
            await conn.start_episode({})
            out[i] = [np.asarray((await conn.act(o))["actions"]) for _ in range(2)]

    async def both():
        out = [None, None]
        async with anyio.create_task_group() as tg:
            for i in range(2):
                tg.start_soon(session, observation(10 + i), out, i)
        return out

    out = anyio.run(both)
    for i in range(2):
        want = in_process(policy, observation(10 + i), 10)[0]
        for action in out[i]:
            np.testing.assert_allclose(action, want, atol=1e-6)


def test_predict_batch_is_one_policy_query_per_fs(policy, monkeypatch):
    server = FlowVLAModelServer(policy=policy, replan=1)
    calls = []
    forward = FlowVLAPolicy.forward
    monkeypatch.setattr(
        FlowVLAPolicy,
        "forward",
        lambda self, td, **kw: calls.append(td.batch_size) or forward(self, td, **kw),
    )
    obs = [observation(i) for i in range(3)] + [{**observation(3), "fs": 10}]
    replies = server.predict_batch(obs, [None] * 4)
    assert calls == [torch.Size([3]), torch.Size([1])]
    monkeypatch.undo()
    for o, reply in zip(obs, replies, strict=True):
        np.testing.assert_allclose(
            reply["actions"], in_process(policy, o, o.get("fs", 1)), atol=1e-6
        )


def test_a_bad_observation_gets_an_error_and_the_session_goes_on(policy, serve):
    url = serve(FlowVLAModelServer(policy=policy, replan=1))
    bad = observation(0)
    bad["images"] = {"wrist": bad["images"]["wrist"]}
    big = observation(0)
    big["images"]["agentview"] = np.zeros((64, 64, 3), np.uint8)

    async def go():
        async with Connection(url, max_retries=2) as conn:
            await conn.start_episode({})
            errors = []
            for o in (bad, big):
                with pytest.raises(RuntimeError) as err:
                    await conn.act(o)
                errors.append(str(err.value))
            return errors, np.asarray((await conn.act(observation(0)))["actions"])

    errors, action = anyio.run(go)
    assert "lacks 'images/agentview'" in errors[0]
    assert "(64, 64, 3)" in errors[1] and "resize=True" in errors[1]
    assert action.shape == (4,)


def test_resize_brings_the_benchmark_images_to_the_policy_size(policy):
    server = FlowVLAModelServer(policy=policy, resize=True, replan=1)
    o = observation(3)
    colours = {
        "agentview": [200, 30, 90],
        "wrist": [10, 250, 128],
    }  # constant: exact after resizing
    small = {**o, "images": {k: np.full((S, S, 3), c, np.uint8) for k, c in colours.items()}}
    big = {**o, "images": {k: np.full((4 * S, 4 * S, 3), c, np.uint8) for k, c in colours.items()}}
    np.testing.assert_array_equal(
        server.predict(big, None)["actions"], server.predict(small, None)["actions"]
    )


@pytest.mark.parametrize("kwargs, needle", [({"replan": 7}, r"replan must be an integer in \[1, H=6\]"),
                                            ({"replan": 0}, "replan must be"), ({"fs": 0}, r"fs \(flow steps\) must")])  # fmt: skip
def test_bad_server_settings_are_refused(policy, kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        FlowVLAModelServer(policy=policy, **kwargs)
    with pytest.raises(ValueError, match="exactly one of"):
        FlowVLAModelServer()


def test_noise_scale_reaches_the_adapter(policy):
    server = FlowVLAModelServer(policy=policy, fs=10, replan=1, noise_scale=0.0)
    assert server.adapter.noise_scale == 0.0
    with pytest.raises(ValueError, match="noise_scale must be a"):
        FlowVLAModelServer(policy=policy, noise_scale=float("nan"))
