"""The tabletop demos written as a LeRobot v2.1 dataset (:func:`export_lerobot`), from the
format's spec with Hugging Face ``datasets``, as LeRobot's v2 writer does; the layout and
columns are :mod:`torchrl_flowvla.data.lerobot_format`'s. The export ends with a seal
(:mod:`torchrl_flowvla.data.export_seal`): every file's checksum."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tensordict import TensorDict
from tensordict.utils import NestedKey

from torchrl_flowvla.data.export_seal import write_seal
from torchrl_flowvla.data.lerobot_format import EXTRA
from torchrl_flowvla.data.lerobot_v3 import export_target
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.io import atomic_write_text, write_json

__all__ = ["export_lerobot"]

CODEBASE_VERSION = "v2.1"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"


def _hwc(steps: TensorDict, key: NestedKey) -> list[np.ndarray]:
    """``[n, 3, S, S]`` frames as ``n`` HWC arrays (what an HF ``Image`` feature encodes)."""
    return list(steps.get(key).permute(0, 2, 3, 1).numpy())


def export_lerobot(demos: TabletopDemos, root: str | Path, *, fps: int = 10) -> Path:
    """Writes ``demos`` as a LeRobot v2.1 dataset at ``root`` (refused if it exists). The
    dataset is built beside ``root`` and renamed into place, so a killed export leaves no
    half-written dataset."""
    from datasets import Dataset, Features, Image, Sequence, Value

    root, tmp, task_ids = export_target(demos, root)
    cfg = demos.manifest["config"]
    s, state_dim, action_dim = cfg["image_size"], cfg["state_dim"], cfg["action_dim"]
    task_index = {tid: k for k, tid in enumerate(task_ids)}
    features = Features(
        {
            "image": Image(),
            "wrist_image": Image(),
            "state": Sequence(Value("float32"), length=state_dim),
            "actions": Sequence(Value("float32"), length=action_dim),
            "timestamp": Value("float32"),
            "frame_index": Value("int64"),
            "episode_index": Value("int64"),
            "index": Value("int64"),
            "task_index": Value("int64"),
            **{k: Value(v) for k, v in EXTRA.items()},
        }
    )
    episodes, index = [], 0
    for k, row in enumerate(demos.manifest["episodes"]):
        steps = demos.storage[row["start"] : row["start"] + row["length"]]
        n = row["length"]
        table = {
            "image": _hwc(steps, ("observation", "image")),
            "wrist_image": _hwc(steps, ("observation", "wrist_image")),
            "state": steps["observation", "state"].numpy().tolist(),
            "actions": steps["action"].numpy().tolist(),
            "timestamp": (np.arange(n) / fps).astype(np.float32).tolist(),
            "frame_index": list(range(n)),
            "episode_index": [k] * n,
            "index": list(range(index, index + n)),
            "task_index": [task_index[row["task_id"]]] * n,
            "next.done": steps["next", "done"].reshape(-1).tolist(),
            "next.reward": steps["next", "reward"].reshape(-1).tolist(),
            "next.success": steps["next", "success"].reshape(-1).tolist(),
            "init_index": steps["init_index"].tolist(),
        }
        path = tmp / DATA_PATH.format(episode_chunk=k // CHUNKS_SIZE, episode_index=k)
        path.parent.mkdir(parents=True, exist_ok=True)
        Dataset.from_dict(table, features=features).to_parquet(str(path))
        episodes.append(
            {
                "episode_index": k,
                "tasks": [demos.instruction(row["task_id"])],
                "length": n,
                # ours, so an exported tabletop dataset keeps its suites and tasks
                "suite": row["suite"],
                "task": row["task"],
                "task_id": row["task_id"],
            }
        )
        index += n
    image = {"dtype": "image", "shape": [s, s, 3], "names": ["height", "width", "channel"]}
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "torchrl_flowvla_tabletop",
        "total_episodes": len(episodes),
        "total_frames": index,
        "total_tasks": len(task_ids),
        "total_videos": 0,
        "total_chunks": (len(episodes) - 1) // CHUNKS_SIZE + 1,
        "chunks_size": CHUNKS_SIZE,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": {
            "image": image,
            "wrist_image": image,
            "state": {"dtype": "float32", "shape": [state_dim], "names": ["state"]},
            "actions": {"dtype": "float32", "shape": [action_dim], "names": ["actions"]},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
            **{k: {"dtype": v, "shape": [1], "names": None} for k, v in EXTRA.items()},
        },
    }
    write_json(tmp / "meta" / "info.json", info)
    tasks = [{"task_index": task_index[t], "task": demos.instruction(t)} for t in task_ids]
    atomic_write_text(tmp / "meta" / "tasks.jsonl", "".join(json.dumps(t) + "\n" for t in tasks))
    atomic_write_text(
        tmp / "meta" / "episodes.jsonl", "".join(json.dumps(e) + "\n" for e in episodes)
    )
    write_seal(tmp)  # every file's checksum, last
    tmp.rename(root)
    return root
