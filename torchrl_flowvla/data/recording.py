"""Episodes recorded from any TorchRL env on the canonical VLA keys, in the demos' shape.

:func:`record_episodes` rolls a policy (scripted, random or trained) out in environments
that emit ``("observation", "image" | "wrist_image" | "state")``, ``language_instruction``
and ``success`` (the tabletop suites, :func:`~torchrl_flowvla.envs.libero.make_libero_env`)
and returns a :class:`RecordedDemos`: ``storage``, ``manifest`` and ``instruction`` laid
out as :class:`~torchrl_flowvla.data.tabletop_demos.TabletopDemos` lays them out, so the
LeRobot writers (:func:`~torchrl_flowvla.data.lerobot_v3.export_lerobot_v3`) write it
unchanged. The end-to-end LIBERO test records real LIBERO episodes with it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.data.source import DemoSourceMixin
from torchrl_flowvla.data.tabletop_dataset import norm_stats_of

__all__ = ["RecordedDemos", "record_episodes"]

#: what each recorded step keeps (the writers' columns)
OBSERVATION_KEYS = ("image", "wrist_image", "state")


@dataclass
class RecordedDemos(DemoSourceMixin):
    """Recorded episodes, back to back in ``storage`` (one row per step), with a manifest
    of :class:`~torchrl_flowvla.data.tabletop_dataset.TabletopDemos`' form: a
    :class:`~torchrl_flowvla.data.source.DemoSource` (``norm_stats`` from its steps)."""

    storage: TensorDictBase
    manifest: dict
    path: Path = Path("<recorded>")

    @property
    def norm_stats(self) -> dict:
        return {
            "action": norm_stats_of(self.storage.get("action")),
            "state": norm_stats_of(self.storage.get(("observation", "state"))),
        }


def _instruction(td: TensorDictBase) -> str:
    text = td.get("language_instruction", None)
    if text is None:
        raise KeyError("the env emits no 'language_instruction'; record_episodes needs one")
    text = text.tolist() if hasattr(text, "tolist") else text
    while isinstance(text, list):
        text = text[0]
    return str(text)


def record_episodes(
    make_env: Callable[[str, int, int], EnvBase],
    jobs: Sequence[tuple[str, int, int]],
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    max_steps: int,
    task_id: Callable[[str, int], int] | None = None,
    robot_type: str = "unknown",
) -> RecordedDemos:
    """One episode per ``(suite, task, init_index)`` job, each in a fresh
    ``make_env(suite, task, init_index)`` (closed after it), ``policy`` writing ``"action"``
    into each step, for at most ``max_steps`` steps or until the env is done.

    ``task_id(suite, task)`` numbers the tasks (default: in the order the jobs name them).
    The manifest records the image size, state and action widths the env emitted and
    ``robot_type`` (the LeRobot writers' ``info.json`` field). Each step keeps the
    observation, the action, ``("next", done | terminated | truncated | success | reward)``,
    its episode, task id, init index and step number."""
    if not jobs:
        raise ValueError("jobs is empty: name at least one (suite, task, init_index)")
    if not is_int(max_steps) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    ids: dict[tuple[str, int], int] = {}
    steps, rows, instructions, start = [], [], {}, 0
    for episode, (suite, task, init) in enumerate(jobs):
        key = (str(suite), int(task))
        tid = int(task_id(*key)) if task_id is not None else ids.setdefault(key, len(ids))
        env = make_env(str(suite), int(task), int(init))
        try:
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
        finally:
            env.close()
        n = rollout.shape[0]
        instructions[str(tid)] = _instruction(rollout[0])
        nxt = rollout.get("next")
        done = nxt.get("done").reshape(n, 1).bool()
        success = nxt.get("success", torch.zeros(n, 1, dtype=torch.bool)).reshape(n, 1).bool()
        terminated = nxt.get("terminated", success).reshape(n, 1).bool()
        steps.append(
            TensorDict(
                {
                    "observation": rollout.get("observation").select(*OBSERVATION_KEYS),
                    "action": rollout.get("action").float(),
                    "next": {
                        "done": done,
                        "terminated": terminated,
                        "truncated": nxt.get("truncated", done & ~terminated).reshape(n, 1).bool(),
                        "success": success,
                        "reward": nxt.get("reward", success.float()).reshape(n, 1).float(),
                    },
                    "episode": torch.full((n,), episode, dtype=torch.int64),
                    "task_id": torch.full((n,), tid, dtype=torch.int64),
                    "init_index": torch.full((n,), int(init), dtype=torch.int64),
                    "step": torch.arange(n, dtype=torch.int64),
                },
                [n],
            )
        )
        rows.append(
            {
                "suite": key[0],
                "task": key[1],
                "task_id": tid,
                "init_index": int(init),
                "length": n,
                "episode": episode,
                "start": start,
            }  # fmt: skip
        )
        start += n
    storage = torch.cat(steps)
    image = storage.get(("observation", "image"))
    manifest = {
        "config": {
            "format": "recorded",
            "robot_type": robot_type,
            "image_size": int(image.shape[-1]),
            "state_dim": int(storage.get(("observation", "state")).shape[-1]),
            "action_dim": int(storage.get("action").shape[-1]),
        },
        "committed_steps": start,
        "episodes": rows,
        "instructions": instructions,
    }
    return RecordedDemos(storage, manifest)
