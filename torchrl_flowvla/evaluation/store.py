"""A cell's files on disk: its identity (``eval_config.json``: the evaluation and a digest
of the policy, :func:`policy_digests`), its episode rows (``episodes.jsonl``, one per
finished episode, checked by :func:`valid_row`, appended and fsynced one at a time by
:class:`CellStore`) and the quarantine of a corrupt cell."""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from pathlib import Path

from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.io import atomic_write_text, write_json
from torchrl_flowvla.policies.config import LEVER_DEFAULTS

__all__ = [
    "IDENTITY",
    "JSONL",
    "LEVER_BATCHES",
    "ROW_FIELDS",
    "CellStore",
    "policy_digests",
    "quarantine",
    "valid_row",
]

#: the FlowVLAConfig fields added after the first cells, in the order they were added
LEVER_BATCHES = (
    ("pooling", "film", "language_mode"),
    ("backbone", "vlm", "freeze_backbone"),
    ("language_keypoints",),
    ("aux_target_weight",),
)

JSONL = "episodes.jsonl"
IDENTITY = "eval_config.json"


#: the fields and types every episode row has
ROW_FIELDS = {"suite": str, "task": int, "init_index": int, "fs": int, "success": bool}


def valid_row(row, config: EvalConfig) -> bool:
    """Whether ``row`` is a well-formed episode row of ``config`` (its fields typed, its fs
    and job among the config's)."""
    if not isinstance(row, dict):
        return False
    for name, kind in ROW_FIELDS.items():
        value = row.get(name)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            return False
    return row["fs"] in config.fs and row.get("r", config.replan) == config.replan


def quarantine(directory: Path, why: str) -> Path:
    """Moves a corrupt cached cell's files aside (``<dir>/corrupt-<time>/``), with a
    warning, so it is recomputed; returns where they went."""
    aside = directory / f"corrupt-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    aside.mkdir(parents=True, exist_ok=True)
    for name in (IDENTITY, JSONL):
        if (directory / name).exists():
            os.replace(directory / name, aside / name)
    warnings.warn(f"{directory}: {why}; refused, moved to {aside} and recomputed", stacklevel=3)
    return aside


def policy_digests(policy) -> list[str]:
    """A policy's identity in a cell: a digest of its config and weights. The first (written
    to new cells) leaves out every config field added later while it is off, as run keys do,
    so a cell evaluated before those fields existed still finds its policy; the others are
    the forms that cells written while some of them were hashed have (each batch of
    :data:`LEVER_BATCHES` kept in turn)."""
    whole = policy.config.to_dict()
    digests = []
    for kept in range(len(LEVER_BATCHES) + 1):
        dropped = {name for batch in LEVER_BATCHES[kept:] for name in batch}
        config = {k: v for k, v in whole.items() if not (k in dropped and LEVER_DEFAULTS[k] == v)}
        h = hashlib.sha256(json.dumps(config, sort_keys=True).encode())
        for name, tensor in sorted(policy.state_dict().items()):
            h.update(name.encode())
            h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        digests.append(h.hexdigest()[:16])
    return digests


class CellStore:
    """One evaluated cell's folder: claims it for an identity, then keeps its episode rows.

    Args:
        out_dir: the cell's folder.
        config: the evaluation (rows of another fs or ``r`` are not this cell's).
    """

    def __init__(self, out_dir: str | Path, config: EvalConfig) -> None:
        self.out_dir, self.config = Path(out_dir), config

    @property
    def jsonl(self) -> Path:
        return self.out_dir / JSONL

    def claim(self, identity: dict, *, legacy: tuple = (), overwrite: bool = False) -> None:
        """Writes ``identity`` to ``eval_config.json``. A folder that holds another
        evaluation is refused, naming the differing fields, unless ``overwrite`` (then its
        rows are discarded); a corrupt identity is quarantined. An identity whose policy
        digest is one of ``legacy`` (the same policy under an older digest form) is kept
        as written."""
        path = self.out_dir / IDENTITY
        old = None
        if path.exists():
            try:
                old = json.loads(path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError):
                quarantine(self.out_dir, f"{IDENTITY} is corrupt")
        identity = dict(identity)
        if old is not None and old.get("policy") in legacy:
            identity["policy"] = old["policy"]
        if old is not None and old != identity:
            if not overwrite:
                diff = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k))
                raise ValueError(
                    f"{self.out_dir} holds results of a different evaluation (differing: "
                    f"{diff}); choose another out_dir or pass overwrite=true"
                )
            self.jsonl.unlink(missing_ok=True)
        write_json(path, identity)

    def finished(self) -> list[dict]:
        """The rows already in ``episodes.jsonl``; a torn last line from a kill, or any row
        that is not a well-formed episode of this evaluation, is skipped."""
        if not self.jsonl.exists():
            return []
        rows = []
        for line in self.jsonl.read_bytes().decode("utf-8", "replace").splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if valid_row(row, self.config):
                rows.append(row)
        return rows

    def repair(self) -> None:
        """Rewrites ``episodes.jsonl`` with its well-formed rows only: a torn last line (a
        kill mid-write) or a corrupt row is refused, with a warning, and its episode runs
        again."""
        if not self.jsonl.exists():
            return
        raw = self.jsonl.read_bytes()
        rows = self.finished()
        n_lines = len([line for line in raw.splitlines() if line.strip()])
        if len(rows) != n_lines or not raw.endswith(b"\n"):
            bad = n_lines - len(rows)
            if bad > 1 or raw.endswith(b"\n"):
                warnings.warn(
                    f"{self.jsonl}: {bad} corrupt episode rows refused; they are rerun",
                    stacklevel=3,
                )
            atomic_write_text(self.jsonl, "".join(json.dumps(r) + "\n" for r in rows))

    def append(self, row: dict) -> None:
        """Appends one finished episode's row, flushed and fsynced."""
        with open(self.jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
