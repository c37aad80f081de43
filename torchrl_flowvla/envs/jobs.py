"""``EpisodeQueue``: evaluation jobs ``(suite, task, init_index)`` that env workers claim,
one per episode, from a shared file.

Every worker of a ``ParallelEnv`` (or a collector) holds the same queue; at each reset a
:class:`~torchrl_flowvla.envs.TabletopEnv` built with ``jobs=queue`` claims the next job
under a file lock. Each episode therefore starts from exactly its job's init state,
whatever the worker count and however the episodes interleave. The queue holds paths
only, so it pickles into spawned worker processes.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Collection, Sequence
from pathlib import Path

from torchrl_flowvla.envs import suites as T

Job = tuple[str, int, int]


def check_jobs(jobs: Sequence, n_init_states: int = T.N_INIT_STATES) -> list[Job]:
    """``jobs`` as ``[(suite, task, init_index), ...]``; raises ``ValueError`` naming the
    first unknown suite or task, or init index outside ``[0, n_init_states)``."""
    out = []
    for job in jobs:
        if len(job) != 3:
            raise ValueError(f"a job is (suite, task, init_index), got {job!r}")
        suite, task, init = job
        if str(suite).startswith("libero_"):  # real LIBERO (envs/libero.py)
            from torchrl_flowvla.envs.libero import check_libero_job

            out.append(check_libero_job(suite, task, init))
            continue
        T.get_task(str(suite), int(task))  # names a bad suite or task
        if isinstance(init, bool) or not 0 <= int(init) < n_init_states:
            raise ValueError(
                f"init_index must be in [0, {n_init_states}), got {init!r} in job {job!r}"
            )
        out.append((str(suite), int(task), int(init)))
    return out


class EpisodeQueue:
    """A file-backed list of jobs and a claim counter, shared by processes.

    Args:
        root: a directory for the queue's two files (``jobs.json``, ``counter``).
        jobs: the jobs to load (see :meth:`load`); None attaches to an existing queue.
    """

    def __init__(self, root: str | Path, jobs: Sequence | None = None) -> None:
        self.root = Path(root)
        self._cache: tuple[int, list[Job], frozenset[int]] | None = None
        if jobs is not None:
            self.load(jobs)
        elif not (self.root / "jobs.json").exists():
            raise FileNotFoundError(f"no episode queue at {self.root} (give jobs=...)")

    def __getstate__(self):
        return {"root": str(self.root)}

    def __setstate__(self, state):
        self.root, self._cache = Path(state["root"]), None

    def load(self, jobs: Sequence, *, every_frame: Collection[int] = ()) -> None:
        """Replaces the queue's jobs and rewinds the counter (a new generation).
        ``every_frame``: indices of the jobs whose every frame is used (recorded videos),
        which an env that renders only where a policy reads must render at every step."""
        jobs = check_jobs(jobs)
        every = sorted({int(i) for i in every_frame})
        if every and not (0 <= every[0] and every[-1] < len(jobs)):
            raise ValueError(f"every_frame indices must be in [0, {len(jobs)}), got {every}")
        self.root.mkdir(parents=True, exist_ok=True)
        with self._locked() as counter:
            generation = self._read(counter)[0] + 1
            tmp = self.root / "jobs.json.tmp"
            data = {"generation": generation, "jobs": jobs, "every_frame": every}
            tmp.write_text(json.dumps(data))
            os.replace(tmp, self.root / "jobs.json")
            self._write(counter, generation, 0)

    def claim(self) -> tuple[int, Job] | None:
        """The next ``(index, job)``, or None once every job is claimed."""
        with self._locked() as counter:
            generation, position = self._read(counter)
            jobs = self._jobs(generation)
            if position >= len(jobs):
                return None
            self._write(counter, generation, position + 1)
        return position, jobs[position]

    def every_frame(self, index: int) -> bool:
        """Whether job ``index`` of the generation last claimed from needs every frame (see
        :meth:`load`); read from what :meth:`claim` already loaded, without a lock."""
        return self._cache is not None and index in self._cache[2]

    def claimed(self) -> int:
        """How many jobs of the current generation have been claimed."""
        with self._locked() as counter:
            return self._read(counter)[1]

    def peek(self) -> Job | None:
        """The queue's first job (claimed or not), or None when it holds none."""
        with self._locked() as counter:
            jobs = self._jobs(self._read(counter)[0])
        return jobs[0] if jobs else None

    def __len__(self) -> int:
        with self._locked() as counter:
            return len(self._jobs(self._read(counter)[0]))

    # -- files ---------------------------------------------------------------------------
    def _locked(self):
        return _Locked(self.root / "counter")

    @staticmethod
    def _read(counter) -> tuple[int, int]:
        counter.seek(0)
        text = counter.read().split()
        return (int(text[0]), int(text[1])) if len(text) == 2 else (0, 0)

    @staticmethod
    def _write(counter, generation: int, position: int) -> None:
        counter.seek(0)
        counter.truncate()
        counter.write(f"{generation} {position}")
        counter.flush()

    def _jobs(self, generation: int) -> list[Job]:
        if self._cache is None or self._cache[0] != generation:
            data = json.loads((self.root / "jobs.json").read_text())
            every = frozenset(data.get("every_frame", ()))
            self._cache = (data["generation"], [tuple(j) for j in data["jobs"]], every)
        return self._cache[1]


class _Locked:
    """An exclusively locked, open counter file (created empty when missing)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self):
        self.file = open(self.path, "a+")  # noqa: SIM115 - closed in __exit__
        fcntl.flock(self.file, fcntl.LOCK_EX)
        return self.file

    def __exit__(self, *exc):
        fcntl.flock(self.file, fcntl.LOCK_UN)
        self.file.close()
