"""The seal of a dataset this package exported: a blake2b checksum of every file under its
root, kept in ``meta/torchrl_flowvla_files.json``, so a changed byte anywhere (an edited
``meta/`` file included, however consistently it was edited) is refused naming the file.

LeRobot's own datasets carry no such record: for them, :class:`LeRobotDemos
<torchrl_flowvla.data.lerobot_format.LeRobotDemos>` checks ``meta/`` against the frames'
own columns instead, which catches an inconsistent edit but not a consistent one."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

from torchrl_flowvla.io import DatasetError, write_json

__all__ = ["SEAL", "check_seal", "is_sealed", "write_seal"]

SEAL = "meta/torchrl_flowvla_files.json"
SEAL_FORMAT = 1


def _digest(file: Path) -> str:
    h = hashlib.blake2b(digest_size=16)
    with open(file, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files(root: Path, parts: Sequence[str] | None) -> list[str]:
    tops = [root / p for p in parts] if parts is not None else [root]
    found = {str(f.relative_to(root)) for top in tops if top.exists() for f in top.rglob("*")}
    return sorted(f for f in found if (root / f).is_file() and f != SEAL)


def write_seal(root: str | Path) -> Path:
    """Writes the seal of every file under ``root`` (an export's scratch folder, before it
    is renamed into place)."""
    root = Path(root)
    files = {name: _digest(root / name) for name in _files(root, None)}
    write_json(root / SEAL, {"format": SEAL_FORMAT, "files": files})
    return root / SEAL


def is_sealed(root: str | Path) -> bool:
    return (Path(root) / SEAL).exists()


def check_seal(root: str | Path, parts: Sequence[str] | None = None) -> None:
    """Every sealed file under ``parts`` (folders of ``root``; all when None) is there with
    its checksum, and no file was added there; else a :class:`DatasetError` naming each."""
    root = Path(root)
    seal_file = root / SEAL
    try:
        seal = json.loads(seal_file.read_bytes().decode("utf-8"))
        files = seal["files"]
        if seal.get("format") != SEAL_FORMAT or not isinstance(files, dict):
            raise ValueError(f"format {seal.get('format')!r}")
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
        raise DatasetError(f"{seal_file} is not a readable seal ({err}); it is corrupt") from err
    prefixes = None if parts is None else tuple(f"{p}/" for p in parts)
    wanted = {n: d for n, d in files.items() if prefixes is None or n.startswith(prefixes)}
    present = _files(root, parts)
    bad = sorted(n for n in set(wanted) | set(present) if n not in present or n not in wanted)
    bad += sorted(n for n in wanted if n in present and _digest(root / n) != wanted[n])
    if bad:
        raise DatasetError(
            f"{', '.join(str(root / n) for n in bad)}: not as exported ({seal_file} records "
            "every file's checksum): added, removed, modified or corrupt"
        )
