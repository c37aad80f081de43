"""LeRobot-format datasets: train from a local one (:class:`LeRobotDemos`), and the
format's key maps and versions. The export of the tabletop demos to it is
:mod:`torchrl_flowvla.data.lerobot_export`.

:class:`LeRobotDemos` reads the v2.0 and v2.1 layouts (images in parquet or in mp4) and
v3.0 (many episodes per file, mp4 cameras: :mod:`torchrl_flowvla.data.lerobot_v3`). The
v2.1 layout, the one ``physical-intelligence/libero`` (OpenPI's LIBERO training set) uses::

    meta/info.json        codebase_version, fps, features (dtype, shape, names), paths
    meta/tasks.jsonl      {"task_index", "task"} per instruction
    meta/episodes.jsonl   {"episode_index", "tasks", "length", ...} per episode
    data/chunk-000/episode_000000.parquet   one row per frame

Frame columns: ``image`` and ``wrist_image`` (HF ``Image`` features, PNG, ``[S, S, 3]``),
``state`` ``[8]``, ``actions`` ``[A]``, ``timestamp``, ``frame_index``, ``episode_index``,
``index``, ``task_index``. The ``lerobot`` package itself cannot be installed here (it
pins torch 2.10 with CUDA wheels and needs torchvision), so :func:`~torchrl_flowvla.data.lerobot_export.export_lerobot` writes
the format from its spec with Hugging Face ``datasets``, as LeRobot's v2 writer does.

:class:`LeRobotDemos` reads a local root (nothing is downloaded) with ``datasets`` and maps
its columns onto the canonical VLA keys with TorchRL's ``lerobot_columns_to_tensordict``
and a key map (:data:`LIBERO_KEY_MAP` by default). It exposes what
:class:`~torchrl_flowvla.data.tabletop_demos.TabletopDemos` does (``storage``,
``manifest``, ``norm_stats``), so :class:`ChunkLoader`, :func:`split_episodes` and the
tabletop recipe train from it unchanged.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey
from torchrl.data import TensorStorage
from torchrl.data.datasets.lerobot import lerobot_columns_to_tensordict

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.data.export_seal import check_seal, is_sealed
from torchrl_flowvla.data.lerobot_v3 import (
    read_episodes,
    read_tasks,
    video_columns,
)
from torchrl_flowvla.data.source import DemoSourceMixin
from torchrl_flowvla.data.tabletop_dataset import norm_stats_of
from torchrl_flowvla.io import DatasetError

__all__ = [
    "LIBERO_KEY_MAP",
    "KEY_MAPS",
    "LeRobotDemos",
    "is_lerobot_dataset",
    "SUPPORTED_VERSIONS",
]

#: dataset column -> canonical key, as ``physical-intelligence/libero`` names its columns
LIBERO_KEY_MAP: dict[str, NestedKey] = {
    "image": ("observation", "image"),
    "wrist_image": ("observation", "wrist_image"),
    "state": ("observation", "state"),
    "actions": "action",
    "task": "language_instruction",
}
#: LeRobot's own schema (``observation.images.*``, ``observation.state``, ``action``), as
#: its v3.0 datasets name their columns; the two cameras are ``image`` and ``wrist_image``
LEROBOT_KEY_MAP: dict[str, NestedKey] = {
    "observation.images.image": ("observation", "image"),
    "observation.images.wrist_image": ("observation", "wrist_image"),
    "observation.state": ("observation", "state"),
    "action": "action",
    "task": "language_instruction",
}
#: named key maps (``data.key_map=<name>`` in the recipe): ours (what export_lerobot
#: writes), OpenPI's LIBERO set (``physical-intelligence/libero``: the same names; 256x256
#: ``image`` and ``wrist_image``, 8-D ``state``, 7-D ``actions``) and LeRobot's own schema
KEY_MAPS: dict[str, dict[str, NestedKey]] = {
    "ours": LIBERO_KEY_MAP,
    "openpi_libero": LIBERO_KEY_MAP,
    "lerobot": LEROBOT_KEY_MAP,
}
SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
# per-frame columns of ours beyond LeRobot's required ones (LeRobot keeps extra features)
EXTRA = {"next.done": "bool", "next.reward": "float32", "next.success": "bool",
         "init_index": "int64"}  # fmt: skip


def resize_frames(frames: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 ``[n, 3, H, W]`` frames resized to ``[n, 3, size, size]`` (``cv2.INTER_AREA``
    when shrinking, bilinear when growing)."""
    import cv2

    shrink = size < frames.shape[-1]
    interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    hwc = frames.permute(0, 2, 3, 1).numpy()
    out = np.stack([cv2.resize(f, (size, size), interpolation=interpolation) for f in hwc])
    return torch.from_numpy(out).permute(0, 3, 1, 2).contiguous()


def is_lerobot_dataset(path: str | Path) -> bool:
    return (Path(path) / "meta" / "info.json").exists()


def _read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        raise DatasetError(f"{path} is missing: not a LeRobot v2 dataset")
    try:
        rows = [
            json.loads(line) for line in path.read_bytes().decode().splitlines() if line.strip()
        ]
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path} is not valid JSON lines ({err}); it is corrupt") from err
    if not all(isinstance(r, dict) for r in rows):
        raise DatasetError(f"{path} holds a line that is not a JSON object; it is corrupt")
    return rows


class LeRobotDemos(DemoSourceMixin):
    """A local LeRobot-format dataset, a :class:`~torchrl_flowvla.data.source.DemoSource`
    in :class:`TabletopDemos`' shape.

    Args:
        root: the dataset directory (``meta/info.json``, ``data/``).

    Keyword Args:
        key_map: dataset column -> canonical key (default :data:`LIBERO_KEY_MAP`); the
            columns mapped to ``("observation", "image" | "wrist_image" | "state")``,
            ``"action"`` and ``"language_instruction"`` are required.
        action_dim: the action width the caller expects; a dataset of another width is
            refused.
        image_size: when set, both cameras are resized to ``image_size`` square at load
            time (OpenPI's LIBERO transform resizes the 256x256 frames to the model's size;
            ``cv2.INTER_AREA``). None keeps the stored size.
        verify: check every file against the seal of a dataset this package exported
            (:mod:`~torchrl_flowvla.data.export_seal`) before reading it; ``meta/`` is
            checked at every open.
    """

    REQUIRED = (
        ("observation", "image"),
        ("observation", "wrist_image"),
        ("observation", "state"),
        "action",
        "language_instruction",
    )

    def __init__(
        self,
        root: str | Path,
        *,
        key_map: Mapping[str, NestedKey] | None = None,
        action_dim: int | None = None,
        image_size: int | None = None,
        verify: bool = False,
    ) -> None:
        self.path = Path(root)
        if image_size is not None and (not is_int(image_size) or image_size < 1):
            raise ValueError(f"image_size must be an integer >= 1 or None, got {image_size!r}")
        self.image_size = image_size
        meta = self.path / "meta"
        if not (meta / "info.json").exists():
            raise DatasetError(f"{self.path} is not a LeRobot dataset (no meta/info.json)")
        self.sealed = is_sealed(self.path)  # exported by this package: every file checked
        if self.sealed:  # first: a changed byte is named before anything reads it
            check_seal(self.path, ["meta"] if not verify else None)
        try:
            self.info = json.loads((meta / "info.json").read_bytes().decode())
            if not isinstance(self.info, dict):
                raise ValueError("not a JSON object")
        except (UnicodeDecodeError, ValueError) as err:
            raise DatasetError(f"{meta / 'info.json'} is not valid JSON ({err})") from err
        self.version = str(self.info.get("codebase_version"))
        if self.version not in SUPPORTED_VERSIONS:
            raise DatasetError(
                f"{self.path} is a LeRobot {self.version} dataset (its {meta / 'info.json'}); "
                "the readable layouts are "
                f"{SUPPORTED_VERSIONS}"
            )
        if isinstance(key_map, str):
            if key_map not in KEY_MAPS:
                raise ValueError(
                    f"unknown key map {key_map!r}; the named ones are {sorted(KEY_MAPS)}"
                )
            key_map = KEY_MAPS[key_map]
        self.key_map = {
            k: tuple(v) if isinstance(v, list) else v
            for k, v in (LIBERO_KEY_MAP if key_map is None else key_map).items()
        }
        features = self.info.get("features", {})
        columns = {**features, "task": {"dtype": "string"}}  # the task comes from task_index
        for target in self.REQUIRED:
            names = [k for k, v in self.key_map.items() if v == target]
            if not names:
                raise DatasetError(f"the key map maps no column to {target!r} ({self.key_map})")
            if names[0] not in columns:
                raise DatasetError(
                    f"{self.path} has no column {names[0]!r} (mapped to {target!r}); its "
                    f"columns are {sorted(features)}"
                )
        try:
            self._load(action_dim)
        except DatasetError:
            raise
        except Exception as err:  # noqa: BLE001 - a read failure is a corrupt dataset
            if self.sealed:
                check_seal(self.path)  # names the changed file, if one is
            raise DatasetError(
                f"cannot read the frames of {self.path} ({type(err).__name__}: {err}); the "
                "dataset is corrupt"
            ) from err

    def verify(self) -> None:
        """Checks every file against the export's seal (``meta/torchrl_flowvla_files.json``);
        a dataset this package did not export has none, and nothing more is checked."""
        if self.sealed:
            check_seal(self.path)

    def _column(self, target: NestedKey) -> str:
        return next(k for k, v in self.key_map.items() if v == target)

    def _load(self, action_dim: int | None) -> None:
        from datasets import load_dataset

        files = sorted(str(p) for p in (self.path / "data").rglob("*.parquet"))
        if not files:
            raise DatasetError(f"no parquet files under {self.path / 'data'}")
        frames = load_dataset("parquet", data_files=files, split="train").with_format("torch")
        if self.version.startswith("v3"):
            tasks, episodes = read_tasks(self.path), read_episodes(self.path)
        else:
            tasks = {
                int(t["task_index"]): t["task"]
                for t in _read_jsonl(self.path / "meta" / "tasks.jsonl")
            }
            episodes = _read_jsonl(self.path / "meta" / "episodes.jsonl")
        features = self.info.get("features", {})
        videos = [k for k, v in features.items() if v.get("dtype") == "video"]
        wanted = [self._column(t) for t in self.REQUIRED if t != "language_instruction"]
        from_video = [c for c in wanted if c in videos]
        wanted = [c for c in wanted if c not in videos]
        wanted += ["episode_index", "frame_index", "task_index"]
        wanted += [c for c in EXTRA if c in frames.column_names]
        missing = [c for c in wanted if c not in frames.column_names]
        if missing:
            raise DatasetError(f"{self.path}: the frames lack the columns {missing}")
        columns = {name: frames[name][:] for name in wanted}
        order = torch.argsort(
            columns["episode_index"] * 10**9 + columns["frame_index"], stable=True
        )
        columns = {k: v[order] for k, v in columns.items()}
        if from_video:  # decoded from the mp4s, at each episode's timestamps
            decoded = video_columns(
                self.path, self.info, episodes, from_video,
                columns["frame_index"].numpy(), columns["episode_index"].numpy(),
            )  # fmt: skip
            for key, value in decoded.items():
                columns[key] = torch.from_numpy(value)
        unknown = sorted(set(columns["task_index"].unique().tolist()) - set(tasks))
        if unknown:
            raise DatasetError(
                f"{self.path}: the frames' task_index {unknown[:5]} are not in meta/tasks.jsonl"
            )
        columns["task"] = [tasks[int(i)] for i in columns["task_index"].tolist()]
        self._check_episodes(episodes, columns)
        data = lerobot_columns_to_tensordict(columns, key_map=dict(self.key_map))
        for cam in ("image", "wrist_image"):  # CHW, as the envs emit them
            image = data.get(("observation", cam))
            if image.shape[-1] == 3 and image.shape[1] != 3:  # HWC (datasets' torch format
                image = image.permute(0, 3, 1, 2).contiguous()  # gives CHW already)
            if self.image_size is not None and image.shape[-1] != self.image_size:
                image = resize_frames(image, self.image_size)
            data.set(("observation", cam), image)
        action = data.get("action")
        if action_dim is not None and action.shape[-1] != action_dim:
            raise DatasetError(
                f"{self.path}: actions have width {action.shape[-1]}, the config asks for "
                f"action_dim={action_dim}"
            )
        self.storage, self.manifest = self._tabletop_layout(data, episodes, columns["task"])
        self.norm_stats = {
            "action": norm_stats_of(data.get("action")),
            "state": norm_stats_of(data.get(("observation", "state"))),
        }

    def _check_episodes(self, episodes: list[dict], columns: dict) -> None:
        """meta/episodes.jsonl against the frames: every episode listed once, with the
        frames' length, its ``tasks`` naming the instruction of its frames' ``task_index``,
        and (an exported tabletop set's) ``task_id`` naming one instruction throughout."""
        meta = {}
        for e in episodes:
            k = e.get("episode_index")
            if not is_int(k) or k in meta:
                raise DatasetError(
                    f"{self.path}: meta/episodes.jsonl lists episode_index {k!r} "
                    "(not an integer, or twice)"
                )
            meta[k] = e
        episode = columns["episode_index"]
        ids, counts = torch.unique_consecutive(episode, return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
        by_task_id: dict[int, str] = {}
        for k, start, count in zip(ids.tolist(), starts.tolist(), counts.tolist(), strict=True):
            e = meta.get(k)
            if e is None:
                raise DatasetError(f"{self.path}: episode {k} has frames but no meta/episodes row")
            if "length" in e and int(e["length"]) != count:
                raise DatasetError(
                    f"{self.path}: episode {k} has {count} frames but length {e['length']} in "
                    "meta/episodes.jsonl"
                )
            texts = set(columns["task"][start : start + count])
            listed = e.get("tasks")
            if listed is not None and not texts <= set(listed):
                raise DatasetError(
                    f"{self.path}: episode {k}'s frames have tasks {sorted(texts)} but "
                    f"meta/episodes.jsonl lists {listed}; the dataset is corrupt"
                )
            if "task_id" in e:
                tid, text = int(e["task_id"]), columns["task"][start]
                if by_task_id.setdefault(tid, text) != text:
                    raise DatasetError(
                        f"{self.path}: task_id {tid} names two instructions ({by_task_id[tid]!r}"
                        f" and episode {k}'s {text!r}) in meta/episodes.jsonl; the dataset is "
                        "corrupt"
                    )

    def _tabletop_layout(self, data: TensorDict, episodes: list[dict], texts: list[str]):
        """The storage and manifest of :class:`TabletopDemos` from the mapped frames."""
        n = data.shape[0]
        episode = data.get("episode").long()
        starts = torch.cat([torch.tensor([0]), (episode[1:] != episode[:-1]).nonzero()[:, 0] + 1])
        lengths = torch.diff(torch.cat([starts, torch.tensor([n])]))
        meta = {int(e["episode_index"]): e for e in episodes}
        task_index = data.get("task_index").long()
        rows, instructions = [], {}
        task_id = torch.empty(n, dtype=torch.int64)
        for start, length in zip(starts.tolist(), lengths.tolist(), strict=True):
            k = int(episode[start])
            e = meta.get(k, {})
            tid = int(e.get("task_id", task_index[start]))
            task_id[start : start + length] = tid
            instructions[str(tid)] = texts[start]
            rows.append(
                {
                    "suite": e.get("suite", "lerobot"),
                    "task": int(e.get("task", task_index[start])),
                    "task_id": tid,
                    "episode": k,
                    "start": start,
                    "length": length,
                }
            )
        last = torch.zeros(n, 1, dtype=torch.bool)
        last[(starts + lengths - 1)] = True
        done = (
            data.get(("next", "done")).reshape(n, 1).bool()
            if ("next", "done") in data.keys(True)
            else last
        )
        success = (
            data.get(("next", "success")).reshape(n, 1).bool()
            if ("next", "success") in data.keys(True)
            else done
        )
        reward = (
            data.get(("next", "reward")).reshape(n, 1).float()
            if ("next", "reward") in data.keys(True)
            else success.float()
        )
        init = (
            data.get("init_index").long() if "init_index" in data.keys() else torch.full((n,), -1)
        )
        storage = TensorDict(
            {
                "observation": data.get("observation").select("image", "wrist_image", "state"),
                "action": data.get("action").float(),
                "next": {
                    "done": done,
                    "terminated": success,
                    "truncated": done & ~success,
                    "success": success,
                    "reward": reward,
                },  # fmt: skip
                "episode": episode,
                "task_id": task_id,
                "init_index": init,
                "step": data.get("frame").long(),
            },
            [n],
        )
        storage.set(("observation", "state"), storage.get(("observation", "state")).float())
        s = storage.get(("observation", "image")).shape[-1]
        manifest = {
            "config": {
                "format": "lerobot",
                "codebase_version": self.info.get("codebase_version"),
                "fingerprint": self._fingerprint(),
                "fps": self.info.get("fps"),
                "image_size": int(s),
                "state_dim": int(storage.get(("observation", "state")).shape[-1]),
                "action_dim": int(storage.get("action").shape[-1]),
            },
            "committed_steps": n,
            "episodes": rows,
            "instructions": instructions,
        }
        return TensorStorage(storage, max_size=n), manifest

    def _fingerprint(self) -> str:
        """A hash of the metadata and of each parquet file's name and size (what a run's
        config hash names the dataset by)."""
        import hashlib

        h = hashlib.sha256()
        if self.version.startswith("v3"):
            metas = [self.path / "meta" / n for n in ("info.json", "tasks.parquet")]
            metas += sorted((self.path / "meta" / "episodes").rglob("*.parquet"))
        else:
            metas = [self.path / "meta" / n for n in ("info.json", "tasks.jsonl", "episodes.jsonl")]
        for f in metas:
            h.update(f.read_bytes())
        data = sorted((self.path / "data").rglob("*.parquet"))
        data += (
            sorted((self.path / "videos").rglob("*.mp4")) if (self.path / "videos").exists() else []
        )
        for f in data:
            h.update(f"{f.relative_to(self.path)}:{f.stat().st_size}".encode())
        h.update(json.dumps({str(k): str(v) for k, v in self.key_map.items()}).encode())
        return h.hexdigest()[:16]


if __name__ == "__main__":  # the command's old path: it lives in torchrl_flowvla.export_lerobot
    from torchrl_flowvla.export_lerobot import main

    main()
