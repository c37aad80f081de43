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

This module is the writer and its CLI: ``python -m torchrl_flowvla.data.tabletop_demos
out=data/tabletop n=50`` (``key=value`` options, as every command of the package takes). The dataset it writes is read by
:class:`~torchrl_flowvla.data.tabletop_dataset.TabletopDemos` and batched by
:class:`~torchrl_flowvla.data.chunk_loader.ChunkLoader` (both importable from here too).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import (
    LazyMemmapStorage,
)
from tqdm.auto import tqdm

from torchrl_flowvla._checks import is_real
from torchrl_flowvla.data.tabletop_dataset import (
    FORMAT_VERSION,
    MANIFEST_CHECKSUM,
    MAX_DEMOS_PER_TASK,
    STEP_KEYS,
    STORE_KEYS,
    _read_manifest,
    _write_manifest,
    content_checksum,
    key_checksums,
    norm_stats_checksum,
    norm_stats_of,
    seal_manifest,
)
from torchrl_flowvla.envs import SUITES, TabletopEnv, get_task, task_id
from torchrl_flowvla.envs.suites import (
    ACTION_DIM,
    N_INIT_STATES,
    STATE_DIM,
    SUITE_VERSION,
    TASKS_PER_SUITE,
    check_suite_version,
)
from torchrl_flowvla.io import DatasetError, atomic_write_text, write_json


def _jobs(suites: Sequence[str], tasks: Sequence[int], n: int) -> list[tuple[str, int, int]]:
    return [(s, t, i) for s in suites for t in tasks for i in range(n)]


def _config(suites, tasks, n, image_size, expert_seed, dart_noise=0.0, suite_version=1) -> dict:
    extra = {"dart_noise": float(dart_noise)} if dart_noise else {}  # absent: plain demos
    if suite_version != 1:  # absent: version 1, so every earlier dataset keeps its config
        extra["suite_version"] = int(suite_version)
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
    suite_version: int = SUITE_VERSION,
) -> dict:
    """Writes (or resumes) ``n_per_task`` expert demos per task into ``out_dir``.

    ``stop_after`` stops after that many new episodes (as an interruption would). Returns
    the manifest. Failed expert episodes are recorded, not stored.

    ``dart_noise > 0`` writes expert-corrected demos (DART): the env executes the expert's
    action plus seeded Gaussian noise of that std, and each step stores the expert's clean
    action for the perturbed state as its label. The dataset's config records
    ``dart_noise`` (plain demos have no such field), so the two kinds never mix.

    ``suite_version`` is the benchmark version of the tasks (:data:`~torchrl_flowvla.envs.
    suites.SUITE_VERSIONS`); the config records it unless it is 1 (every dataset written
    before version 2 existed is a version-1 set and keeps its bytes and its hash).
    """
    suites, tasks = list(suites), [int(t) for t in tasks]
    suite_version = check_suite_version(suite_version)
    for s in suites:
        for t in tasks:
            get_task(s, t, suite_version)  # names the bad suite or task before any work
    if not 1 <= n_per_task <= MAX_DEMOS_PER_TASK:
        raise ValueError(f"n_per_task must be in [1, {MAX_DEMOS_PER_TASK}], got {n_per_task}")
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    out = Path(out_dir)
    if not is_real(dart_noise) or not (0.0 <= float(dart_noise) < 1.0):
        raise ValueError(f"dart_noise must be a number in [0, 1), got {dart_noise!r}")
    config = _config(suites, tasks, n_per_task, image_size, expert_seed, dart_noise, suite_version)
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
    max_size = sum(
        get_task(s, t, suite_version).step_limit for s, t, _ in _jobs(suites, tasks, n_per_task)
    )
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
            suite_version=suite_version,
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
    version = int(manifest["config"].get("suite_version", 1))
    manifest["instructions"][str(tid)] = get_task(suite, task, version).instruction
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
            {
                "start": previous,
                "stop": cursor,
                "blake2b": content_checksum(chunk),
                "keys": key_checksums(chunk),  # names the file when the chunk's fails
            }
        )
    manifest["committed_steps"] = cursor
    _write_manifest(out, manifest)


def _finalize(out: Path, manifest: dict, storage) -> None:
    n = manifest["committed_steps"]
    if n == 0:
        raise DatasetError(f"no successful episode was stored in {out}")
    data = storage[:n]
    stats = {
        "action": norm_stats_of(data["action"]),
        "state": norm_stats_of(data["observation", "state"]),
    }
    write_json(out / "norm_stats.json", stats)
    manifest["norm_stats_blake2b"] = norm_stats_checksum((out / "norm_stats.json").read_bytes())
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


if (
    __name__ == "__main__"
):  # the writer's command path: the command lives in torchrl_flowvla.write_demos
    from torchrl_flowvla.write_demos import main

    main()
