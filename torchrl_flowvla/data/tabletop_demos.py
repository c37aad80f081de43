"""Tabletop demonstrations: scripted-expert episodes in a TorchRL replay buffer on disk.

Layout of a dataset directory::

    manifest.json       config, committed step count, one row per episode, failures
    storage/            LazyMemmapStorage (memmap tensors + storage_metadata.json)
    norm_stats.json     mean / std / min / max / q01 / q99 of action and state
    expert_success.md   expert success per task (and .json)

Each stored step (canonical VLA schema; next-step observations are not stored):
``("observation", "image")`` and ``("observation", "wrist_image")`` uint8 ``[3, S, S]``,
``("observation", "state")`` float32 ``[8]``, ``action`` float32 ``[4]``, ``("next",
done | terminated | truncated | success)`` bool ``[1]``, ``("next", "reward")``, and int64
``episode`` (trajectory id), ``task_id``, ``init_index`` and ``step``. Instructions are
stored once per task in the manifest (``instructions``), looked up by ``task_id``.

Writing uses both cores: a TorchRL ``MultiSyncCollector`` runs one
:class:`TabletopEnv` schedule (and a copy of the expert policy) per process; a
``ParallelEnv`` would step both envs in lockstep through the main process, which
measured 3.7x slower here. Episodes are committed in order; ``manifest.json`` is
written atomically after the storage is flushed, so a killed run resumes from the last
commit without duplicating or losing an episode.

CLI: ``python -m torchrl_flowvla.data.tabletop_demos --out data/tabletop --n 50``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import numbers
import shutil
import time
from collections.abc import Iterable, Sequence
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.collectors.utils import split_trajectories
from torchrl.data import (
    LazyMemmapStorage,
    SliceSampler,
    TensorDictReplayBuffer,
    TensorStorage,
)
from torchrl.envs import ActionChunkTransform
from tqdm.auto import tqdm

from torchrl_flowvla.envs import SUITES, TabletopEnv, get_task, task_id
from torchrl_flowvla.envs.tasks import ACTION_DIM, N_INIT_STATES, STATE_DIM, TASKS_PER_SUITE
from torchrl_flowvla.io import DatasetError, atomic_write_text, write_json

#: 2: success needs contact and release, demos start from the "demo" init-state stream,
#: memmaps trimmed to the committed steps, per-commit checksums
FORMAT_VERSION = 2
#: demos per task at most (the issue's "100 demos per task" data lever; the evaluation init
#: states are another set, of :data:`N_INIT_STATES` per task)
MAX_DEMOS_PER_TASK = 100
IMAGE_KEYS = (("observation", "image"), ("observation", "wrist_image"))
STEP_KEYS = (
    *IMAGE_KEYS,
    ("observation", "state"),
    "action",
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "reward"),
    ("next", "success"),
)
STORE_KEYS = (*STEP_KEYS, ("expert", "task_id"), ("expert", "init_index"))


def _jobs(suites: Sequence[str], tasks: Sequence[int], n: int) -> list[tuple[str, int, int]]:
    return [(s, t, i) for s in suites for t in tasks for i in range(n)]


def _config(suites, tasks, n, image_size, expert_seed, dart_noise=0.0) -> dict:
    extra = {"dart_noise": float(dart_noise)} if dart_noise else {}  # absent: plain demos
    return {
        "format_version": FORMAT_VERSION,
        "suites": list(suites),
        "tasks": [int(t) for t in tasks],
        "n_per_task": int(n),
        "image_size": int(image_size),
        "expert_seed": int(expert_seed),
        "init_set": "demo",
        "state_dim": STATE_DIM,
        "action_dim": ACTION_DIM,
        **extra,
    }


def copy_expert_action(td: TensorDict) -> TensorDict:
    """The demo policy: ``action`` = the env's ``("expert", "action")``.

    A plain function, not an ``nn.Module``: a parameter-free module would make the
    collector set up a shared-memory weight-sync scheme whose ``__del__`` can hang at
    interpreter exit after a Ctrl-C (torchrl 0.14).
    """
    td["action"] = td["expert", "action"].clone()
    return td


def write_demos(
    out_dir: str | Path,
    *,
    suites: Sequence[str] = SUITES,
    tasks: Sequence[int] = range(TASKS_PER_SUITE),
    n_per_task: int = 50,
    image_size: int = 64,
    expert_seed: int = 0,
    num_workers: int = 2,
    commit_every: int = 20,
    stop_after: int | None = None,
    progress: bool = True,
    dart_noise: float = 0.0,
) -> dict:
    """Writes (or resumes) ``n_per_task`` expert demos per task into ``out_dir``.

    ``stop_after`` stops after that many new episodes (as an interruption would). Returns
    the manifest. Failed expert episodes are recorded, not stored.

    ``dart_noise > 0`` writes expert-corrected demos (DART): the env executes the expert's
    action plus seeded Gaussian noise of that std, and each step stores the expert's clean
    action for the perturbed state as its label. The dataset's config records
    ``dart_noise`` (plain demos have no such field), so the two kinds never mix.
    """
    suites, tasks = list(suites), [int(t) for t in tasks]
    for s in suites:
        for t in tasks:
            get_task(s, t)  # names the bad suite or task before any work
    if not 1 <= n_per_task <= MAX_DEMOS_PER_TASK:
        raise ValueError(f"n_per_task must be in [1, {MAX_DEMOS_PER_TASK}], got {n_per_task}")
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    out = Path(out_dir)
    if (
        isinstance(dart_noise, bool)
        or not isinstance(dart_noise, int | float)
        or not (0.0 <= float(dart_noise) < 1.0)
    ):
        raise ValueError(f"dart_noise must be a number in [0, 1), got {dart_noise!r}")
    config = _config(suites, tasks, n_per_task, image_size, expert_seed, dart_noise)
    manifest_path = out / "manifest.json"
    if manifest_path.exists():
        manifest = _read_manifest(out, sealed=False)
        if manifest["config"] != config:
            raise DatasetError(
                f"{out} holds a dataset with another config {manifest['config']}; "
                f"asked for {config}. Use another --out or delete it."
            )
    else:
        manifest = {
            "config": config,
            "committed_steps": 0,
            "episodes": [],
            "failed": [],
            "instructions": {},
        }
    done = {(e["suite"], e["task"], e["init_index"]) for e in manifest["episodes"]}
    done |= {(e["suite"], e["task"], e["init_index"]) for e in manifest["failed"]}
    todo = [j for j in _jobs(suites, tasks, n_per_task) if j not in done]
    if manifest.get("finalized"):  # complete, stats written and memmaps trimmed
        if MANIFEST_CHECKSUM not in manifest:  # written before manifests were checksummed
            manifest = seal_manifest(out)
        return manifest
    max_size = sum(get_task(s, t).step_limit for s, t, _ in _jobs(suites, tasks, n_per_task))
    storage = _open_storage(out / "storage", max_size, manifest["committed_steps"])
    if not todo:
        _finalize(out, manifest, storage)
        return manifest

    workers = max(1, min(num_workers, len(todo)))
    schedules = [todo[w::workers] for w in range(workers)]
    # torchrl's multi-process collector sets this process's torch threads when it starts and
    # again at shutdown (to min(threads at torchrl import, threads + workers)): a recipe run
    # with threads=1 would then train on two OpenMP threads after writing its demos
    threads = torch.get_num_threads()
    factories = [
        partial(
            TabletopEnv,
            schedule=sch,
            image_size=image_size,
            init_set="demo",
            # the demo init states are one seeded stream per task: a 100-demo set's first 50
            # are the 50-demo set's
            n_init_states=max(N_INIT_STATES, int(n_per_task)),
            expert=True,
            expert_seed=expert_seed,
            action_noise=float(dart_noise),  # the env perturbs what it executes; the stored
        )  # "action" stays the policy's, i.e. the expert's clean action
        for sch in schedules
    ]
    if workers > 1:  # one env and one policy copy per process; batches come back [W, T]
        collector = MultiSyncCollector(
            factories, copy_expert_action, frames_per_batch=128 * workers, total_frames=-1
        )
    else:
        collector = Collector(
            factories[0](), copy_expert_action, frames_per_batch=128, total_frames=-1
        )
    pending: dict[int, list[TensorDict]] = {w: [] for w in range(workers)}
    remaining = {w: len(s) for w, s in enumerate(schedules)}
    cursor = manifest["committed_steps"]
    new_episodes = 0
    start_time = time.time()
    bar = tqdm(total=len(todo), desc="demos", unit="ep", disable=not progress)
    try:
        for batch in collector:
            batch = batch.reshape(workers, -1) if workers > 1 else batch.reshape(1, -1)
            for w in range(workers):
                row = batch[w].select(*STORE_KEYS)  # tensors only: no per-step strings
                live = row["expert", "init_index"].squeeze(-1) >= 0
                ends = (row["next", "done"].squeeze(-1) & live).nonzero().squeeze(-1).tolist()
                start = 0
                for end in [*ends, None]:
                    stop = row.shape[0] if end is None else end + 1
                    segment = row[start:stop][live[start:stop]]
                    start = stop
                    if remaining[w] == 0:
                        continue
                    if segment.shape[0]:
                        pending[w].append(segment)
                    if end is None:
                        break
                    episode = torch.cat(pending[w])
                    pending[w] = []
                    remaining[w] -= 1
                    cursor = _store_episode(storage, manifest, episode, cursor)
                    new_episodes += 1
                    bar.update(1)
                    if new_episodes % commit_every == 0:
                        _commit(out, manifest, storage, cursor)
                    if stop_after is not None and new_episodes >= stop_after:
                        raise _Stop
            if not any(remaining.values()):
                break
    except _Stop:
        pass
    finally:
        bar.close()
        _shutdown(collector)
        torch.set_num_threads(threads)
    manifest["last_run_seconds"] = round(time.time() - start_time, 1)
    _commit(out, manifest, storage, cursor)
    if not any(remaining.values()):
        _finalize(out, manifest, storage)
    return manifest


class _Stop(Exception):
    pass


def _shutdown(collector) -> None:
    """Stops the workers even when a Ctrl-C lands during the (bounded) shutdown."""
    try:
        collector.shutdown(timeout=5.0, raise_on_error=False)
    except KeyboardInterrupt:
        for proc in getattr(collector, "procs", ()):
            if proc.is_alive():
                proc.kill()
        raise
    finally:  # see torchrl_flowvla.compat.shutdown_collector: a scheme's __del__ can deadlock
        for scheme in list((getattr(collector, "_weight_sync_schemes", None) or {}).values()):
            scheme.shutdown()


def _open_storage(path: Path, max_size: int, committed: int) -> LazyMemmapStorage:
    storage = LazyMemmapStorage(max_size, scratch_dir=path, existsok=True)
    if committed > 0:
        meta = path / "storage_metadata.json"
        if not meta.exists():
            raise DatasetError(f"{path} lacks storage_metadata.json; the dataset is corrupt")
        data = json.loads(meta.read_text())
        data["len"] = committed  # drop anything written after the last commit
        atomic_write_text(meta, json.dumps(data))
        storage.loads(path)
    return storage


def _store_episode(storage, manifest: dict, episode: TensorDict, cursor: int) -> int:
    length = episode.shape[0]
    success = bool(episode[-1]["next", "success"])
    first = episode[0]
    tid = int(first["expert", "task_id"])
    suite, task = SUITES[tid // TASKS_PER_SUITE], tid % TASKS_PER_SUITE
    row = {
        "suite": suite,
        "task": task,
        "task_id": tid,
        "init_index": int(first["expert", "init_index"]),
        "length": length,
    }
    # from the task, not the stream: collectors do not refresh non-tensor entries
    manifest["instructions"][str(tid)] = get_task(suite, task).instruction
    if not success:
        manifest["failed"].append(row)
        return cursor
    ep_id = len(manifest["episodes"])
    data = episode.select(*STEP_KEYS).clone()
    data["episode"] = torch.full((length,), ep_id, dtype=torch.int64)
    data["task_id"] = torch.full((length,), tid, dtype=torch.int64)
    data["init_index"] = torch.full((length,), row["init_index"], dtype=torch.int64)
    data["step"] = torch.arange(length, dtype=torch.int64)
    storage.set(torch.arange(cursor, cursor + length), data)
    manifest["episodes"].append({**row, "episode": ep_id, "start": cursor})
    return cursor + length


def _commit(out: Path, manifest: dict, storage, cursor: int) -> None:
    previous = manifest["committed_steps"]
    if cursor > 0:
        storage.dumps(out / "storage")  # flushes the memmaps in place, writes its length
    if cursor > previous:  # a checksum per committed chunk of steps
        chunk = storage[previous:cursor]
        manifest.setdefault("checksums", []).append(
            {"start": previous, "stop": cursor, "blake2b": content_checksum(chunk)}
        )
    manifest["committed_steps"] = cursor
    _write_manifest(out, manifest)


def _finalize(out: Path, manifest: dict, storage) -> None:
    n = manifest["committed_steps"]
    if n == 0:
        raise DatasetError(f"no successful episode was stored in {out}")
    data = storage[:n]
    stats = {
        "action": _stats(data["action"]),
        "state": _stats(data["observation", "state"]),
    }
    write_json(out / "norm_stats.json", stats)
    table = expert_success_table(manifest)
    write_json(out / "expert_success.json", table)
    atomic_write_text(out / "expert_success.md", expert_success_markdown(table))
    _trim_storage(out / "storage", storage, n)
    manifest["finalized"] = True
    _write_manifest(out, manifest)


def _trim_storage(path: Path, storage, n: int) -> None:
    """Rewrites the preallocated memmaps (room for every step limit) at exactly ``n`` steps."""
    trim = path.with_name(path.name + ".trim")
    if trim.exists():
        shutil.rmtree(trim)
    storage[:n].memmap(prefix=trim, copy_existing=True)
    meta = json.loads((path / "storage_metadata.json").read_text())
    meta["len"] = n
    atomic_write_text(trim / "storage_metadata.json", json.dumps(meta))
    old = path.with_name(path.name + ".untrimmed")
    path.rename(old)
    trim.rename(path)
    shutil.rmtree(old)


def _stats(x: torch.Tensor) -> dict:
    x = x.double()
    q = torch.quantile(x[:1_000_000], torch.tensor([0.01, 0.99], dtype=x.dtype), dim=0)
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).values.tolist(),
        "max": x.max(0).values.tolist(),
        "q01": q[0].tolist(),
        "q99": q[1].tolist(),
    }


def expert_success_table(manifest: dict) -> list[dict]:
    rows = {}
    for kind in ("episodes", "failed"):
        for e in manifest[kind]:
            r = rows.setdefault(
                (e["suite"], e["task"]),
                {"suite": e["suite"], "task": e["task"], "success": 0, "attempts": 0, "steps": []},
            )
            r["attempts"] += 1
            r["success"] += kind == "episodes"
            r["steps"].append(e["length"])
    table = []
    for key in sorted(rows, key=lambda k: (SUITES.index(k[0]), k[1])):
        r = rows[key]
        table.append(
            {
                "suite": r["suite"],
                "task": r["task"],
                "instruction": manifest["instructions"].get(
                    str(task_id(r["suite"], r["task"])), ""
                ),
                "success": r["success"],
                "attempts": r["attempts"],
                "success_rate": r["success"] / r["attempts"],
                "mean_steps": float(np.mean(r["steps"])),
            }
        )
    return table


def expert_success_markdown(table: list[dict]) -> str:
    lines = [
        "| suite | task | instruction | success | rate | mean steps |",
        "|---|---|---|---|---|---|",
    ]
    for r in table:
        lines.append(
            f"| {r['suite']} | {r['task']} | {r['instruction']} | "
            f"{r['success']}/{r['attempts']} | {100 * r['success_rate']:.0f}% | "
            f"{r['mean_steps']:.0f} |"
        )
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ loading
def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


EPISODE_FIELDS = {"suite": str, "task": int, "task_id": int, "init_index": int, "length": int}


def _check_manifest(file: Path, manifest) -> dict:
    """Every field of a manifest has the type the loader relies on."""

    def bad(what: str):
        return DatasetError(f"{file}: {what}; the dataset is corrupt")

    if not isinstance(manifest, dict):
        raise bad(f"the manifest is a {type(manifest).__name__}, not an object")
    for key in ("config", "committed_steps", "episodes", "failed", "instructions"):
        if key not in manifest:
            raise bad(f"it lacks the field {key!r}")
    if not isinstance(manifest["config"], dict):
        raise bad(f"'config' is {manifest['config']!r}, not an object")
    steps = manifest["committed_steps"]
    if not _is_int(steps) or steps < 0:
        raise bad(f"'committed_steps' is {steps!r}, not an integer >= 0")
    for kind in ("episodes", "failed"):
        rows = manifest[kind]
        if not isinstance(rows, list):
            raise bad(f"{kind!r} is {rows!r}, not a list")
        fields = dict(EPISODE_FIELDS)
        if kind == "episodes":
            fields |= {"episode": int, "start": int}
        for i, row in enumerate(rows):
            if not isinstance(row, dict):
                raise bad(f"{kind}[{i}] is {row!r}, not an object")
            for name, typ in fields.items():
                value = row.get(name)
                ok = _is_int(value) and value >= 0 if typ is int else isinstance(value, typ)
                if not ok:
                    raise bad(f"{kind}[{i}].{name} is {value!r}, expected {typ.__name__}")
    instructions = manifest["instructions"]
    if not isinstance(instructions, dict) or not all(
        isinstance(k, str) and k.isdigit() and isinstance(v, str) for k, v in instructions.items()
    ):
        raise bad("'instructions' must map task ids to instruction strings")
    checksums = manifest.get("checksums", [])
    if not isinstance(checksums, list) or not all(
        isinstance(c, dict)
        and _is_int(c.get("start"))
        and _is_int(c.get("stop"))
        and isinstance(c.get("blake2b"), str)
        for c in checksums
    ):
        raise bad("'checksums' must be a list of {start, stop, blake2b}")
    return manifest


#: the manifest's own field holding the blake2b of the rest of it
MANIFEST_CHECKSUM = "manifest_blake2b"


def manifest_checksum(manifest: dict) -> str:
    """blake2b of the manifest's content (canonical JSON, every field but its checksum)."""
    body = {k: v for k, v in manifest.items() if k != MANIFEST_CHECKSUM}
    text = json.dumps(body, sort_keys=True, ensure_ascii=False, separators=(",", ":"))
    return hashlib.blake2b(text.encode("utf-8"), digest_size=16).hexdigest()


def _write_manifest(out: Path, manifest: dict) -> None:
    manifest[MANIFEST_CHECKSUM] = manifest_checksum(manifest)
    write_json(Path(out) / "manifest.json", manifest)


def seal_manifest(path: str | Path) -> dict:
    """Adds the manifest checksum to a finished dataset written before manifests had one,
    after checking the whole dataset as ``TabletopDemos(path, verify=True)`` does (the stored
    chunks' checksums, every episode's range and ``task_id``). Returns the sealed manifest."""
    demos = TabletopDemos(path, verify=True, _sealed=False)
    _write_manifest(Path(path), demos.manifest)
    return demos.manifest


def _read_manifest(path: Path, *, sealed: bool = True) -> dict:
    """The checked manifest. ``sealed``: its checksum must be there and match its content
    (the writer reads an unfinished one with ``sealed=False``; a mismatch is refused even
    then)."""
    file = Path(path) / "manifest.json"
    if not file.exists():
        raise DatasetError(
            f"{path} is not a tabletop dataset: {file} is missing "
            "(write one with python -m torchrl_flowvla.data.tabletop_demos)"
        )
    try:
        manifest = json.loads(file.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as err:
        raise DatasetError(f"{file} is not valid UTF-8 ({err}); the dataset is corrupt") from err
    except json.JSONDecodeError as err:
        raise DatasetError(f"{file} is not valid JSON ({err}); the dataset is corrupt") from err
    manifest = _check_manifest(file, manifest)
    stored = manifest.get(MANIFEST_CHECKSUM)
    if stored is None and sealed:
        raise DatasetError(
            f"{file} has no manifest checksum (written before manifests were checksummed): "
            f"seal it once with python -m torchrl_flowvla.data.tabletop_demos --seal {path} "
            "(it verifies the stored data first)"
        )
    if stored is not None and stored != manifest_checksum(manifest):
        raise DatasetError(
            f"{file} does not match its checksum: its content (instructions, episodes, "
            "task ids) was edited after it was written; the dataset is corrupt"
        )
    return manifest


def content_checksum(data: TensorDict) -> str:
    """blake2b of every stored key's bytes (keys sorted), for ``verify=True``."""
    digest = hashlib.blake2b(digest_size=16)
    for key in sorted(data.keys(True, True), key=str):
        digest.update(str(key).encode())
        digest.update(data.get(key).contiguous().view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def _check_memmap_sizes(directory: Path) -> None:
    """Every ``<key>.memmap`` must hold the bytes its ``meta.json`` promises."""
    meta = json.loads((directory / "meta.json").read_text())
    for name, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        if entry.get("type") == "TensorDict":
            _check_memmap_sizes(directory / name)
        elif "shape" in entry and "dtype" in entry:
            file = directory / f"{name}.memmap"
            itemsize = torch.empty((), dtype=getattr(torch, entry["dtype"].split(".")[-1]))
            expected = math.prod(entry["shape"]) * itemsize.element_size()
            size = file.stat().st_size if file.exists() else 0
            if size < expected:
                raise DatasetError(
                    f"cannot read the storage in {directory}: {file.name} is "
                    f"{size} bytes, expected {expected}; it is truncated"
                )


class TabletopDemos:
    """A validated tabletop dataset: ``storage``, ``manifest``, ``norm_stats``.

    Validation checks every manifest field's type, every stored key's shape and dtype (and
    that no key is missing or extra), that state and action are finite, that every stored
    ``task_id`` is one the manifest knows, and that each episode occupies its manifest range
    with ``done`` only at its last step. ``verify=True`` also recomputes the checksum of each
    committed chunk, so a flipped byte anywhere (images included) is caught. Every failure is
    a :class:`DatasetError` saying what is wrong.
    """

    def __init__(self, path: str | Path, *, verify: bool = False, _sealed: bool = True):
        self.path = Path(path)
        self.manifest = _read_manifest(self.path, sealed=_sealed)
        config = self.manifest["config"]
        if config.get("format_version") != FORMAT_VERSION:
            raise DatasetError(
                f"{self.path}: format_version {config.get('format_version')} "
                f"is not the supported {FORMAT_VERSION}"
            )
        n = int(self.manifest["committed_steps"])
        if n <= 0:
            raise DatasetError(f"{self.path} holds no committed steps")
        storage_dir = self.path / "storage"
        try:
            meta = json.loads((storage_dir / "storage_metadata.json").read_text())
            if meta["len"] != n:
                raise DatasetError(
                    f"{storage_dir} holds {meta['len']} steps, the manifest "
                    f"commits {n}; the dataset is corrupt or unfinished"
                )
            _check_memmap_sizes(storage_dir)  # load_memmap would silently zero-extend
            memmap = TensorDict.load_memmap(storage_dir)
            if memmap.shape[0] < n:
                raise DatasetError(
                    f"{storage_dir} has room for {memmap.shape[0]} steps, the "
                    f"manifest commits {n}; the dataset is truncated"
                )
        except DatasetError:
            raise
        except Exception as err:  # noqa: BLE001 - any read failure is a corrupt dataset
            raise DatasetError(f"cannot read the storage in {storage_dir}: {err}") from err
        # the writer's memmaps are preallocated: view exactly the committed steps
        self.storage = TensorStorage(memmap[:n], max_size=n)
        self._validate(n, config)
        if verify:
            self.verify()
        stats_file = self.path / "norm_stats.json"
        if not stats_file.exists():
            raise DatasetError(
                f"{stats_file} is missing: the dataset was not finalised "
                "(rerun the writer with the same arguments to resume)"
            )
        self.norm_stats = json.loads(stats_file.read_text())
        for group, stats in self.norm_stats.items():
            for name, values in stats.items():
                if not all(math.isfinite(v) for v in values):
                    raise DatasetError(f"{stats_file}: {group}.{name} is not finite")

    def _validate(self, n: int, config: dict) -> None:
        data = self.storage[:n]
        s = config.get("image_size")
        if (
            not _is_int(s)
            or not _is_int(config.get("state_dim"))
            or not _is_int(config.get("action_dim"))
        ):
            raise DatasetError(f"{self.path}: config lacks integer image_size/state_dim/action_dim")
        expected = {
            ("observation", "image"): ((3, s, s), torch.uint8),
            ("observation", "wrist_image"): ((3, s, s), torch.uint8),
            ("observation", "state"): ((config["state_dim"],), torch.float32),
            "action": ((config["action_dim"],), torch.float32),
            ("next", "done"): ((1,), torch.bool),
            ("next", "terminated"): ((1,), torch.bool),
            ("next", "truncated"): ((1,), torch.bool),
            ("next", "success"): ((1,), torch.bool),
            ("next", "reward"): ((1,), torch.float32),
            "episode": ((), torch.int64),
            "task_id": ((), torch.int64),
            "init_index": ((), torch.int64),
            "step": ((), torch.int64),
        }
        keys = set(data.keys(True, True))
        extra = keys - set(expected)
        if extra:
            raise DatasetError(
                f"{self.path}: stored steps hold unexpected keys {sorted(map(str, extra))}"
            )
        for key, (shape, dtype) in expected.items():
            if key not in keys:
                raise DatasetError(f"{self.path}: stored steps lack the key {key}")
            value = data.get(key)
            if tuple(value.shape[1:]) != shape or value.dtype != dtype:
                raise DatasetError(
                    f"{self.path}: {key} is {value.dtype} {tuple(value.shape[1:])}"
                    f", expected {dtype} {shape}"
                )
        known = {int(k) for k in self.manifest["instructions"]}
        stored = set(torch.unique(data["task_id"]).tolist())
        if not stored <= known:
            raise DatasetError(
                f"{self.path}: stored task_id {sorted(stored - known)} are not in the manifest's "
                f"instructions (known: {sorted(known)}); the dataset is corrupt"
            )
        for key in (("observation", "state"), "action"):
            bad = ~torch.isfinite(data.get(key)).all(-1)
            if bad.any():
                raise DatasetError(
                    f"{self.path}: non-finite values in {key} at step {int(bad.nonzero()[0])}"
                )
        episode = data["episode"]
        task_ids = data["task_id"]
        done = data["next", "done"].squeeze(-1)
        for row in self.manifest["episodes"]:
            a, b = row["start"], row["start"] + row["length"]
            if b > n or not bool((episode[a:b] == row["episode"]).all()):
                raise DatasetError(
                    f"{self.path}: episode {row['episode']} does not occupy "
                    f"steps [{a}, {b}) as the manifest says"
                )
            if not bool((task_ids[a:b] == row["task_id"]).all()):
                raise DatasetError(
                    f"{self.path}: episode {row['episode']} has task_id {row['task_id']} in the "
                    f"manifest but {sorted(set(task_ids[a:b].tolist()))} in its stored steps; "
                    "the dataset is corrupt"
                )
            if not bool(done[b - 1]) or bool(done[a : b - 1].any()):
                raise DatasetError(
                    f"{self.path}: episode {row['episode']} has done flags away from its last step"
                )

    def verify(self) -> None:
        """Recomputes each committed chunk's checksum; raises :class:`DatasetError` on a mismatch."""
        checksums = self.manifest.get("checksums", [])
        covered = 0
        for entry in checksums:
            a, b = entry["start"], entry["stop"]
            if a != covered or b > len(self):
                raise DatasetError(f"{self.path}: checksum ranges do not tile the committed steps")
            if content_checksum(self.storage[a:b]) != entry["blake2b"]:
                raise DatasetError(
                    f"{self.path}: steps [{a}, {b}) do not match their checksum; the stored data "
                    "was modified or is corrupt"
                )
            covered = b
        if covered != len(self):
            raise DatasetError(
                f"{self.path}: checksums cover {covered} of {len(self)} committed steps"
            )

    def __len__(self) -> int:
        return int(self.manifest["committed_steps"])

    @property
    def num_episodes(self) -> int:
        return len(self.manifest["episodes"])

    def instruction(self, tid: int) -> str:
        return self.manifest["instructions"][str(int(tid))]

    def chunk_loader(
        self,
        horizon: int,
        batch_size: int,
        *,
        seed: int | None = None,
        sampling: str = "steps",
        episodes: Sequence[int] | None = None,
        random_shift: int = 0,
        color_jitter: float = 0.0,
    ) -> ChunkLoader:
        return ChunkLoader(
            self,
            horizon,
            batch_size,
            seed=seed,
            sampling=sampling,
            episodes=episodes,
            random_shift=random_shift,
            color_jitter=color_jitter,
        )


SAMPLING_MODES = ("steps", "episodes")
#: the stored camera keys that training-time augmentation touches
CAMERA_STORAGE_KEYS = (("observation", "image"), ("observation", "wrist_image"))


def augment_images(
    images: torch.Tensor, shift: int, jitter: float, generator: torch.Generator
) -> torch.Tensor:
    """uint8 ``[B, C, S, S]`` -> the same, each image randomly shifted by up to ``shift``
    pixels (edge-padded, then cropped back; DrQ) and its brightness and contrast scaled by
    factors from ``U(1 - jitter, 1 + jitter)``; every draw from ``generator``."""
    b, _, h, w = images.shape
    out = images
    if shift:
        padded = torch.nn.functional.pad(out.float(), (shift,) * 4, mode="replicate")
        dy, dx = torch.randint(0, 2 * shift + 1, (2, b), generator=generator)
        rows = (dy[:, None] + torch.arange(h))[:, None, :, None]  # [B, 1, h, 1]
        cols = (dx[:, None] + torch.arange(w))[:, None, None, :]  # [B, 1, 1, w]
        index = torch.arange(b)[:, None, None, None]
        chans = torch.arange(images.shape[1])[None, :, None, None]
        out = padded[index, chans, rows, cols]
    if jitter:
        factors = 1.0 + (torch.rand(2, b, 1, 1, 1, generator=generator) * 2 - 1) * jitter
        x = out.float() * factors[0]  # brightness
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        out = (x - mean) * factors[1] + mean  # contrast
    return out.round().clamp(0, 255).to(torch.uint8)


class ChunkLoader:
    """Samples ``batch_size`` steps with their next ``horizon`` actions.

    ``sampling="steps"`` (default, as LeRobot does): every stored step (of ``episodes``, all by
    default) is equally likely, drawn from the loader's generator and read from the TorchRL
    storage; each chunk gathers the step's next ``horizon``
    actions inside its episode, repeating the last action past the episode's end (as
    TorchRL's ``ActionChunkTransform`` pads) and flagging those entries in ``action_is_pad``.

    ``sampling="episodes"``: a ``SliceSampler`` picks an episode uniformly, then a window in
    it (``span=(False, True)``, so the last steps are drawn too), and ``ActionChunkTransform``
    turns the window into the chunk of its first step. Short episodes are then over-sampled
    (goal/6 holds 37% of the steps of a goal/6 + goal/8 set and gets 50% of the samples).

    Each sample is a ``[B]`` tensordict with the step's observation, ``("vla_action",
    "chunk")`` ``[B, H, A]``, ``action_is_pad`` ``[B, H]``, ``language_instruction``,
    ``task_id``, ``episode`` and ``step``. The loader owns a ``torch.Generator``
    (:attr:`generator`; its state can be checkpointed) and never touches the global RNG.

    Training-time image augmentation (off by default; a loader with both off draws exactly
    what it drew before they existed), per sample and per camera, from the same generator,
    so a resumed run stays bit-identical:

    - ``random_shift=p``: DrQ's random shift, the image padded by ``p`` pixels (edge
      replication), then cropped back to its size at a random offset;
    - ``color_jitter=j``: brightness and contrast, each scaled by a factor drawn from
      ``U(1 - j, 1 + j)``.

    The held-out and evaluation paths build their own loaders without them.
    """

    def __init__(
        self,
        demos: TabletopDemos,
        horizon: int,
        batch_size: int,
        *,
        seed: int | None = None,
        sampling: str = "steps",
        episodes: Sequence[int] | None = None,
        random_shift: int = 0,
        color_jitter: float = 0.0,
    ):
        if not _is_int(horizon) or not _is_int(batch_size) or horizon < 1 or batch_size < 1:
            raise ValueError(
                f"horizon and batch_size must be integers >= 1, got {horizon!r}, {batch_size!r}"
            )
        if not _is_int(random_shift) or random_shift < 0:
            raise ValueError(f"random_shift must be an integer >= 0, got {random_shift!r}")
        if (
            isinstance(color_jitter, bool)
            or not isinstance(color_jitter, numbers.Real)
            or not 0.0 <= color_jitter < 1.0
        ):
            raise ValueError(f"color_jitter must be a number in [0, 1), got {color_jitter!r}")
        self.random_shift, self.color_jitter = int(random_shift), float(color_jitter)
        if sampling not in SAMPLING_MODES:
            raise ValueError(f"sampling must be one of {SAMPLING_MODES}, got {sampling!r}")
        self.horizon, self.batch_size, self.sampling = int(horizon), int(batch_size), sampling
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(int(seed))
        else:
            self.generator.seed()
        self.storage = demos.storage
        self.instructions = {int(k): v for k, v in demos.manifest["instructions"].items()}
        rows = demos.manifest["episodes"]
        if episodes is not None:
            wanted = {int(e) for e in episodes}
            unknown = sorted(wanted - {r["episode"] for r in rows})
            if unknown or not wanted:
                raise ValueError(f"episodes must name stored episodes, got unknown {unknown[:5]}")
            if sampling != "steps":
                raise ValueError("an episode subset needs sampling='steps'")
            rows = [r for r in rows if r["episode"] in wanted]
        self.episodes = [r["episode"] for r in rows]
        if sampling == "steps":
            end = torch.zeros(len(demos), dtype=torch.int64)
            for row in demos.manifest["episodes"]:
                end[row["start"] : row["start"] + row["length"]] = row["start"] + row["length"]
            self._episode_end = end
            self._actions = demos.storage[: len(demos)]["action"]
            # every step of the chosen episodes is equally likely (LeRobot's sampling)
            self._steps = torch.cat(
                [torch.arange(r["start"], r["start"] + r["length"]) for r in rows]
            )
        else:
            self.buffer = TensorDictReplayBuffer(
                storage=demos.storage,
                sampler=SliceSampler(
                    slice_len=self.horizon,
                    traj_key="episode",
                    span=(False, True),
                    strict_length=False,
                    cache_values=True,
                ),
                batch_size=self.batch_size * self.horizon,
                generator=self.generator,
            )
            self.chunk = ActionChunkTransform(chunk_size=self.horizon)

    def sample(self) -> TensorDict:
        if self.sampling == "steps":
            batch = self._sample_steps()
        else:
            rows, have = [], 0
            while have < self.batch_size:  # a window may come back empty (start past the end)
                chunked = self._sample_windows()
                rows.append(chunked)
                have += chunked.shape[0]
            batch = torch.cat(rows)[: self.batch_size]
        batch["language_instruction"] = NonTensorStack(
            *(self.instructions[int(t)] for t in batch["task_id"])
        )
        if self.random_shift or self.color_jitter:
            for key in CAMERA_STORAGE_KEYS:
                if key in batch.keys(True, True):
                    batch[key] = augment_images(
                        batch[key], self.random_shift, self.color_jitter, self.generator
                    )
        return batch

    def _sample_steps(self) -> TensorDict:
        pick = torch.randint(len(self._steps), (self.batch_size,), generator=self.generator)
        index = self._steps[pick]
        batch = self.storage[index]
        offsets = index.unsqueeze(-1) + torch.arange(self.horizon)  # [B, H]
        last = (self._episode_end[index] - 1).unsqueeze(-1)
        batch["action_is_pad"] = offsets > last
        batch["vla_action", "chunk"] = self._actions[torch.minimum(offsets, last)]
        return batch.exclude(("next", "truncated"))

    def _sample_windows(self) -> TensorDict:
        flat = self.buffer.sample().exclude("index")
        # a window ends where the sampler truncated it or where its episode is done
        flat["next", "window_end"] = flat["next", "truncated"] | flat["next", "done"]
        windows = split_trajectories(flat, done_key="window_end")  # [B', <=H], zero-padded
        windows = windows[windows["mask"][:, 0]].exclude("mask")  # drop all-padding rows
        if windows.shape[1] < self.horizon:  # every window was cut by its episode's end
            pad = (
                windows[:, :1]
                .apply(torch.zeros_like)
                .expand(windows.shape[0], self.horizon - windows.shape[1])
                .clone()
            )
            windows = torch.cat([windows, pad], dim=1)
        first = self.chunk(windows)[:, 0]
        return first.exclude("collector", ("next", "truncated"), ("next", "window_end"))

    def __iter__(self):
        while True:
            yield self.sample()

    def state_dict(self) -> dict:
        """The generator state: a checkpoint resumes the exact batch sequence."""
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


def split_episodes(
    demos: TabletopDemos,
    holdout: float,
    *,
    seed: int = 0,
    tasks: Iterable[tuple[str, int]] | None = None,
):
    """Whole episodes held out for validation: ``round(holdout * n)`` of each task's ``n``
    episodes (at least one when ``holdout > 0``), chosen by a seeded permutation. With
    ``tasks`` (``(suite, task)`` pairs) only those tasks' episodes are used.
    Returns ``(train_episode_ids, heldout_episode_ids)``."""
    if not 0.0 <= holdout < 1.0:
        raise ValueError(f"holdout must be in [0, 1), got {holdout!r}")
    keep = None if tasks is None else {(str(s), int(t)) for s, t in tasks}
    by_task: dict[int, list[int]] = {}
    for row in demos.manifest["episodes"]:
        if keep is not None and (row["suite"], row["task"]) not in keep:
            continue
        by_task.setdefault(row["task_id"], []).append(row["episode"])
    if not by_task:
        raise DatasetError(f"{demos.path} holds no episodes of the tasks {sorted(keep or ())}")
    g = torch.Generator().manual_seed(int(seed))
    train, held = [], []
    for tid in sorted(by_task):
        eps = by_task[tid]
        k = 0 if holdout == 0 else max(1, round(holdout * len(eps)))
        if k >= len(eps):
            raise ValueError(f"task_id {tid} has {len(eps)} episodes: cannot hold out {k}")
        order = torch.randperm(len(eps), generator=g).tolist()
        held += [eps[i] for i in order[:k]]
        train += [eps[i] for i in order[k:]]
    return sorted(train), sorted(held)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="dataset directory (resumed if present)")
    parser.add_argument(
        "--seal",
        metavar="PATH",
        help="verify a finished dataset written before manifests were checksummed, then add "
        "its manifest checksum (nothing is written otherwise)",
    )
    parser.add_argument("--suites", default=",".join(SUITES), help="comma-separated suites")
    parser.add_argument("--tasks", default="0-9", help="task indices, e.g. 0-9 or 0,3,5")
    parser.add_argument("--n", type=int, default=50, help="demos per task")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--expert-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--dart-noise",
        type=float,
        default=0.0,
        help="DART: execute the expert's action plus Gaussian noise of this std, store the "
        "expert's clean action (0: plain demos)",
    )
    args = parser.parse_args(argv)
    if args.seal is not None:
        manifest = seal_manifest(args.seal)
        print(f"verified and sealed {args.seal}: {manifest[MANIFEST_CHECKSUM]}")
        return
    if args.out is None:
        parser.error("--out is required (or --seal PATH)")
    if "-" in args.tasks:
        lo, hi = (int(v) for v in args.tasks.split("-"))
        tasks = list(range(lo, hi + 1))
    else:
        tasks = [int(v) for v in args.tasks.split(",")]
    suites = [s for s in args.suites.split(",") if s]
    manifest = write_demos(
        args.out,
        suites=suites,
        tasks=tasks,
        n_per_task=args.n,
        image_size=args.image_size,
        expert_seed=args.expert_seed,
        num_workers=args.workers,
        dart_noise=args.dart_noise,
    )
    print(
        f"{len(manifest['episodes'])} episodes, {manifest['committed_steps']} steps, "
        f"{len(manifest['failed'])} expert failures, "
        f"{manifest.get('last_run_seconds', 0):.0f} s -> {args.out}"
    )
    md = Path(args.out) / "expert_success.md"
    if md.exists():
        print(md.read_text())


if __name__ == "__main__":
    main()
