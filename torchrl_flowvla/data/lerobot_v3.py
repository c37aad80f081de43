"""LeRobot's v3.0 layout: many episodes per file, relational metadata, mp4 cameras.

::

    meta/info.json                               codebase_version "v3.0", features, paths
    meta/tasks.parquet                           task_index, task
    meta/episodes/chunk-000/file-000.parquet     one row per episode: its length, tasks, the
                                                 data file and rows, each camera's video file
                                                 and [from_timestamp, to_timestamp)
    data/chunk-000/file-000.parquet              one row per frame, many episodes per file
    videos/<key>/chunk-000/file-000.mp4          one camera's frames, episodes back to back

:func:`export_lerobot_v3` writes the tabletop demos in it (cameras encoded as mp4 with
PyAV, LeRobot's AV1 settings by default); :func:`read_tasks`, :func:`read_episodes` and
:func:`video_columns` are what :class:`~torchrl_flowvla.data.lerobot_format.LeRobotDemos`
reads a v3.0 root with (and a v2.x root whose cameras are videos).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from torchrl_flowvla.data.export_seal import write_seal
from torchrl_flowvla.data.lerobot_video import DEFAULT_CODEC, decode_frames, encode_video
from torchrl_flowvla.io import DatasetError, write_json

__all__ = ["export_lerobot_v3", "export_target", "read_tasks", "read_episodes", "video_columns"]

V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V3_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CAMERAS = {"image": ("observation", "image"), "wrist_image": ("observation", "wrist_image")}


def _write_parquet(table: dict, path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pydict(table), str(path))


def export_target(demos, root: str | Path) -> tuple[Path, Path, list[int]]:
    """An export's destination (refused if it exists), the scratch folder beside it that
    is renamed into place when the export is whole (emptied first), and the demos' task
    ids in order (LeRobot's ``task_index`` is a task id's rank)."""
    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} exists; export into a new directory")
    tmp = root.with_name(root.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    return root, tmp, sorted({row["task_id"] for row in demos.manifest["episodes"]})


def export_lerobot_v3(demos, root: str | Path, *, fps: int = 10, codec: dict | None = None) -> Path:
    """Writes ``demos`` (a :class:`TabletopDemos`, or recorded episodes in its shape:
    :class:`~torchrl_flowvla.data.recording.RecordedDemos`) as a LeRobot v3.0 dataset at ``root``
    (refused if it exists; built beside it and renamed into place). One data file, one
    episodes file and one mp4 per camera; ``codec`` overrides :data:`DEFAULT_CODEC`."""
    root, tmp, task_ids = export_target(demos, root)
    codec = {**DEFAULT_CODEC, **(codec or {})}
    cfg = demos.manifest["config"]
    s, state_dim, action_dim = cfg["image_size"], cfg["state_dim"], cfg["action_dim"]
    task_index = {tid: k for k, tid in enumerate(task_ids)}
    frames = {name: [] for name in ("state", "actions", "timestamp", "frame_index",
                                    "episode_index", "index", "task_index", "next.done",
                                    "next.reward", "next.success", "init_index")}  # fmt: skip
    images = {name: [] for name in CAMERAS}
    episodes = {name: [] for name in ("episode_index", "tasks", "length", "data/chunk_index",
                                      "data/file_index", "dataset_from_index",
                                      "dataset_to_index", "suite", "task", "task_id")}  # fmt: skip
    for name in CAMERAS:
        for field in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            episodes[f"videos/{name}/{field}"] = []
    index = 0
    for k, row in enumerate(demos.manifest["episodes"]):
        steps = demos.storage[row["start"] : row["start"] + row["length"]]
        n = row["length"]
        frames["state"] += steps["observation", "state"].numpy().tolist()
        frames["actions"] += steps["action"].numpy().tolist()
        frames["timestamp"] += (np.arange(n) / fps).astype(np.float32).tolist()
        frames["frame_index"] += list(range(n))
        frames["episode_index"] += [k] * n
        frames["index"] += list(range(index, index + n))
        frames["task_index"] += [task_index[row["task_id"]]] * n
        frames["next.done"] += steps["next", "done"].reshape(-1).tolist()
        frames["next.reward"] += steps["next", "reward"].reshape(-1).tolist()
        frames["next.success"] += steps["next", "success"].reshape(-1).tolist()
        frames["init_index"] += steps["init_index"].tolist()
        for name, key in CAMERAS.items():
            images[name].append(steps.get(key).permute(0, 2, 3, 1).numpy())
            episodes[f"videos/{name}/chunk_index"].append(0)
            episodes[f"videos/{name}/file_index"].append(0)
            episodes[f"videos/{name}/from_timestamp"].append(index / fps)
            episodes[f"videos/{name}/to_timestamp"].append((index + n) / fps)
        for field, value in (("episode_index", k), ("tasks", [demos.instruction(row["task_id"])]),
                             ("length", n), ("data/chunk_index", 0), ("data/file_index", 0),
                             ("dataset_from_index", index), ("dataset_to_index", index + n),
                             ("suite", row["suite"]), ("task", row["task"]),
                             ("task_id", row["task_id"])):  # fmt: skip
            episodes[field].append(value)
        index += n
    _write_parquet(frames, tmp / V3_DATA_PATH.format(chunk_index=0, file_index=0))
    _write_parquet(episodes, tmp / V3_EPISODES_PATH.format(chunk_index=0, file_index=0))
    _write_parquet(
        {"task_index": list(range(len(task_ids))),
         "task": [demos.instruction(t) for t in task_ids]},
        tmp / "meta" / "tasks.parquet",
    )  # fmt: skip
    for name in CAMERAS:
        encode_video(
            np.concatenate(images[name]),
            tmp / V3_VIDEO_PATH.format(video_key=name, chunk_index=0, file_index=0),
            fps,
            **codec,
        )
    video = {
        "dtype": "video",
        "shape": [s, s, 3],
        "names": ["height", "width", "channel"],
        "info": {"video.fps": fps, "video.codec": codec["codec"], "video.pix_fmt": codec["pix_fmt"],
                 "video.height": s, "video.width": s, "video.channels": 3},
    }  # fmt: skip
    scalar = {"shape": [1], "names": None}
    info = {
        "codebase_version": "v3.0",
        "robot_type": cfg.get("robot_type", "torchrl_flowvla_tabletop"),
        "total_episodes": len(demos.manifest["episodes"]),
        "total_frames": index,
        "total_tasks": len(task_ids),
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(demos.manifest['episodes'])}"},
        "data_path": V3_DATA_PATH,
        "video_path": V3_VIDEO_PATH,
        "features": {
            "image": video,
            "wrist_image": video,
            "state": {"dtype": "float32", "shape": [state_dim], "names": ["state"]},
            "actions": {"dtype": "float32", "shape": [action_dim], "names": ["actions"]},
            "timestamp": {"dtype": "float32", **scalar},
            "frame_index": {"dtype": "int64", **scalar},
            "episode_index": {"dtype": "int64", **scalar},
            "index": {"dtype": "int64", **scalar},
            "task_index": {"dtype": "int64", **scalar},
            "next.done": {"dtype": "bool", **scalar},
            "next.reward": {"dtype": "float32", **scalar},
            "next.success": {"dtype": "bool", **scalar},
            "init_index": {"dtype": "int64", **scalar},
        },
    }
    write_json(tmp / "meta" / "info.json", info)
    write_seal(tmp)  # every file's checksum, last
    tmp.rename(root)
    return root


def _read_parquet_rows(files: list[Path]) -> list[dict]:
    import pyarrow.parquet as pq

    rows = []
    for f in files:
        try:
            rows += pq.read_table(str(f)).to_pylist()
        except Exception as err:  # noqa: BLE001 - a corrupt file
            raise DatasetError(f"cannot read {f}: {err}") from err
    return rows


def read_tasks(root: Path) -> dict[int, str]:
    """``{task_index: task}`` from ``meta/tasks.parquet`` (a ``task`` column, or LeRobot's
    own layout: the task strings as the pandas index)."""
    path = root / "meta" / "tasks.parquet"
    if not path.exists():
        raise DatasetError(f"{path} is missing: not a LeRobot v3.0 dataset")
    rows = _read_parquet_rows([path])
    out = {}
    for row in rows:
        text = row.get("task", row.get("__index_level_0__"))
        if text is None or "task_index" not in row:
            raise DatasetError(f"{path} rows need task_index and task, got {sorted(row)}")
        out[int(row["task_index"])] = str(text)
    return out


def read_episodes(root: Path) -> list[dict]:
    """The rows of ``meta/episodes/**/*.parquet``, by episode index."""
    files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    if not files:
        raise DatasetError(f"no meta/episodes/*.parquet under {root}: not a LeRobot v3.0 dataset")
    return sorted(_read_parquet_rows(files), key=lambda r: int(r["episode_index"]))


def video_columns(
    root: Path, info: dict, episodes: list[dict], keys: list[str], frame_index, episode_index
) -> dict[str, np.ndarray]:
    """Each video feature in ``keys`` as uint8 ``[N, H, W, 3]`` aligned with the frames
    (``episode_index``/``frame_index`` arrays, sorted by episode then frame): episode ``e``'s
    frame ``i`` is its video file's frame at ``from_timestamp + i / fps`` (v3.0), or at
    ``i / fps`` in the episode's own file (v2.x)."""
    fps = float(info["fps"])
    v3 = str(info.get("codebase_version", "")).startswith("v3")
    template = info.get("video_path")
    if not template:
        raise DatasetError(f"{root}/meta/info.json has video features but no video_path")
    meta = {int(e["episode_index"]): e for e in episodes}
    episode_index, frame_index = np.asarray(episode_index), np.asarray(frame_index)
    out = {}
    for key in keys:
        parts = []
        for e in dict.fromkeys(episode_index.tolist()):
            rows = frame_index[episode_index == e]
            if v3:
                m = meta.get(int(e))
                if m is None:
                    raise DatasetError(f"{root}: episode {e} has frames but no meta/episodes row")
                try:
                    chunk = int(m[f"videos/{key}/chunk_index"])
                    file = int(m[f"videos/{key}/file_index"])
                    start = float(m[f"videos/{key}/from_timestamp"])
                except KeyError as err:
                    raise DatasetError(
                        f"{root}: meta/episodes lacks {err.args[0]!r} for episode {e}"
                    ) from None
                path = root / template.format(video_key=key, chunk_index=chunk, file_index=file)
            else:
                chunk = int(e) // int(info.get("chunks_size", 1000))
                path = root / template.format(
                    episode_chunk=chunk, video_key=key, episode_index=int(e)
                )
                start = 0.0
            parts.append(decode_frames(path, start + rows / fps))
        out[key] = np.concatenate(parts)
    return out
