"""The tabletop demo dataset on disk: its manifest (checked, checksummed, sealed), its
storage and norm stats, read as :class:`TabletopDemos` (the layout is described in
:mod:`torchrl_flowvla.data.tabletop_demos`, whose writer makes it)."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import (
    TensorStorage,
)

from torchrl_flowvla._checks import is_int, is_real
from torchrl_flowvla.data.source import DemoSourceMixin
from torchrl_flowvla.io import DatasetError, write_json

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


def norm_stats_of(x: torch.Tensor) -> dict:
    """Mean, std, min, max and the 1st and 99th percentiles of ``x`` ``[n, d]`` per
    dimension (the first million rows for the percentiles), as lists."""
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
    if not is_int(steps) or steps < 0:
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
                ok = is_int(value) and value >= 0 if typ is int else isinstance(value, typ)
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
        and is_int(c.get("start"))
        and is_int(c.get("stop"))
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
    version = manifest["config"].get("format_version")
    if version != FORMAT_VERSION:  # before the checksum: another format has its own rules
        newer = is_int(version) and version > FORMAT_VERSION
        raise DatasetError(
            f"{path} is a format_version {version!r} dataset (its {file}); this package reads "
            "format "
            f"{FORMAT_VERSION}: "
            + (
                "it was written by a newer torchrl_flowvla, upgrade to read it"
                if newer
                else "write it anew with python -m torchrl_flowvla.data.tabletop_demos "
                "out=NEW_DIR (no checksum or seal makes another format readable)"
            )
        )
    stored = manifest.get(MANIFEST_CHECKSUM)
    if stored is None and sealed:
        raise DatasetError(
            f"{file} has no manifest checksum (written before manifests were checksummed): "
            f"seal it once with python -m torchrl_flowvla.data.tabletop_demos seal={path} "
            "(it verifies the stored data first)"
        )
    if stored is not None and stored != manifest_checksum(manifest):
        raise DatasetError(
            f"{file} does not match its checksum: its content (instructions, episodes, "
            "task ids) was edited after it was written; the dataset is corrupt"
        )
    return manifest


def dataset_suite_version(path: str | Path) -> int | None:
    """The benchmark version of the tabletop demos at ``path`` (1 when its config names
    none), or None when ``path`` holds no tabletop dataset (yet)."""
    if not (Path(path) / "manifest.json").exists():
        return None
    return int(_read_manifest(Path(path), sealed=False)["config"].get("suite_version", 1))


def content_checksum(data: TensorDict) -> str:
    """blake2b of every stored key's bytes (keys sorted), for ``verify=True``."""
    digest = hashlib.blake2b(digest_size=16)
    for key in sorted(data.keys(True, True), key=str):
        digest.update(str(key).encode())
        digest.update(data.get(key).contiguous().view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def key_checksums(data: TensorDict) -> dict[str, str]:
    """blake2b of each stored key's bytes, by its memmap's path under ``storage/``
    (``observation/image``): what names the file when a chunk's checksum fails."""
    return {
        "/".join(k if isinstance(k, tuple) else (k,)): hashlib.blake2b(
            data.get(k).contiguous().view(torch.uint8).numpy().tobytes(), digest_size=16
        ).hexdigest()
        for k in sorted(data.keys(True, True), key=str)
    }


def _read_json(file: Path):
    """A dataset's JSON file, or a :class:`DatasetError` naming it."""
    try:
        return json.loads(file.read_bytes().decode("utf-8"))
    except FileNotFoundError as err:
        raise DatasetError(f"{file} is missing; the dataset is incomplete") from err
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{file} is not valid JSON ({err}); the dataset is corrupt") from err


def _memmap_file(path: Path, key) -> str:
    """The memmap file that holds ``key`` under ``path/storage``."""
    parts = key if isinstance(key, tuple) else (key,)
    return str(path / "storage" / Path(*parts[:-1], f"{parts[-1]}.memmap"))


def _meta_file(path: Path, key) -> str:
    """The ``meta.json`` that lists ``key`` under ``path/storage``."""
    parts = key if isinstance(key, tuple) else (key,)
    return str(path / "storage" / Path(*parts[:-1], "meta.json"))


def _check_memmap_sizes(directory: Path) -> None:
    """Every ``<key>.memmap`` must hold the bytes its ``meta.json`` promises (each
    ``meta.json`` read and its dtypes checked, a bad one named)."""
    meta_file = directory / "meta.json"
    meta = _read_json(meta_file)
    if (
        not isinstance(meta, dict)
        or not {"_type", "shape"} <= set(meta)
        or not isinstance(meta["shape"], list)
        or not all(is_int(d) for d in meta["shape"])
    ):
        raise DatasetError(
            f"{meta_file} is not a TensorDict's metadata (no _type and shape); the dataset is "
            "corrupt"
        )
    for name, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        if entry.get("type") == "TensorDict":
            _check_memmap_sizes(directory / name)
        elif "shape" in entry and "dtype" in entry:
            file = directory / f"{name}.memmap"
            name_ = str(entry["dtype"])
            dtype = getattr(torch, name_.removeprefix("torch."), None)
            dtype = dtype if name_.startswith("torch.") else None
            shape, batch = entry["shape"], meta["shape"]
            if not isinstance(dtype, torch.dtype) or not (
                isinstance(shape, list)
                and all(is_int(d) and d >= 0 for d in shape)
                and shape[: len(batch)] == batch  # the TensorDict's own batch shape
            ):
                raise DatasetError(
                    f"{meta_file}: {name} has dtype {entry['dtype']!r} and shape {shape!r}, "
                    f"not a torch dtype and a shape of batch {batch}; the dataset is corrupt"
                )
            itemsize = torch.empty((), dtype=dtype)
            expected = math.prod(shape) * itemsize.element_size()
            size = file.stat().st_size if file.exists() else 0
            if size != expected:
                raise DatasetError(
                    f"{file} is {size} bytes, but {meta_file} promises {expected} for it; one "
                    "of the two is truncated or corrupt"
                )


def norm_stats_checksum(raw: bytes) -> str:
    """blake2b of ``norm_stats.json``'s bytes, kept in the manifest (which its own checksum
    covers) by the writer since the manifest field ``norm_stats_blake2b`` exists."""
    return hashlib.blake2b(raw, digest_size=16).hexdigest()


def _read_norm_stats(file: Path, manifest: dict) -> dict:
    """``norm_stats.json``: present, matching the manifest's digest of it where the manifest
    has one, and ``{group: {statistic: [finite numbers]}}``; else a :class:`DatasetError`."""
    if not file.exists():
        raise DatasetError(
            f"{file} is missing: the dataset was not finalised "
            "(rerun the writer with the same arguments to resume)"
        )
    raw = file.read_bytes()
    expected = manifest.get("norm_stats_blake2b")
    if expected is not None and norm_stats_checksum(raw) != expected:
        raise DatasetError(
            f"{file} does not match the manifest's checksum of it: it was modified or is corrupt"
        )
    stats = _read_json(file)
    if not isinstance(stats, dict) or not stats:
        raise DatasetError(f"{file} is not a JSON object of statistics; the dataset is corrupt")
    for group, values in stats.items():
        if not isinstance(values, dict):
            raise DatasetError(f"{file}: {group} is not an object of statistics")
        for name, row in values.items():
            if not isinstance(row, list) or not all(is_real(v) and math.isfinite(v) for v in row):
                raise DatasetError(f"{file}: {group}.{name} is not a list of finite numbers")
    return stats


class TabletopDemos(DemoSourceMixin):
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
        n = int(self.manifest["committed_steps"])
        if n <= 0:
            raise DatasetError(f"{self.path} holds no committed steps")
        storage_dir = self.path / "storage"
        try:
            meta_file = storage_dir / "storage_metadata.json"
            meta = _read_json(meta_file)
            if not isinstance(meta, dict) or meta.get("len") != n:
                raise DatasetError(
                    f"{meta_file}: the storage holds "
                    f"{meta.get('len') if isinstance(meta, dict) else meta!r} steps, the "
                    f"manifest commits {n}; the dataset is corrupt or unfinished"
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
        self.norm_stats = _read_norm_stats(self.path / "norm_stats.json", self.manifest)

    @property
    def suite_version(self) -> int:
        """The benchmark version its tasks were written at (1 when the config names none)."""
        return int(self.manifest["config"].get("suite_version", 1))

    def _validate(self, n: int, config: dict) -> None:
        data = self.storage[:n]
        s = config.get("image_size")
        if (
            not is_int(s)
            or not is_int(config.get("state_dim"))
            or not is_int(config.get("action_dim"))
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
            files = sorted({_meta_file(self.path, k) for k in extra})
            raise DatasetError(
                f"{', '.join(files)}: stored steps hold unexpected keys {sorted(map(str, extra))}"
            )
        for key, (shape, dtype) in expected.items():
            if key not in keys:
                raise DatasetError(f"{_meta_file(self.path, key)}: stored steps lack the key {key}")
            value = data.get(key)
            if tuple(value.shape[1:]) != shape or value.dtype != dtype:
                raise DatasetError(
                    f"{_memmap_file(self.path, key)}: {key} is {value.dtype} "
                    f"{tuple(value.shape[1:])}, expected {dtype} {shape}"
                )
        known = {int(k) for k in self.manifest["instructions"]}
        stored = set(torch.unique(data["task_id"]).tolist())
        if not stored <= known:
            raise DatasetError(
                f"{_memmap_file(self.path, 'task_id')}: stored task_id {sorted(stored - known)} "
                f"are not in the manifest's instructions (known: {sorted(known)}); the dataset "
                "is corrupt"
            )
        for key in (("observation", "state"), "action"):
            bad = ~torch.isfinite(data.get(key)).all(-1)
            if bad.any():
                raise DatasetError(
                    f"{_memmap_file(self.path, key)}: non-finite values in {key} at step "
                    f"{int(bad.nonzero()[0])}"
                )
        episode = data["episode"]
        task_ids = data["task_id"]
        done = data["next", "done"].squeeze(-1)
        for row in self.manifest["episodes"]:
            a, b = row["start"], row["start"] + row["length"]
            if b > n or not bool((episode[a:b] == row["episode"]).all()):
                raise DatasetError(
                    f"{_memmap_file(self.path, 'episode')}: episode {row['episode']} does not "
                    f"occupy steps [{a}, {b}) as the manifest says"
                )
            if not bool((task_ids[a:b] == row["task_id"]).all()):
                raise DatasetError(
                    f"{_memmap_file(self.path, 'task_id')}: episode {row['episode']} has task_id "
                    f"{row['task_id']} in the manifest but {sorted(set(task_ids[a:b].tolist()))} "
                    "in its stored steps; the dataset is corrupt"
                )
            if not bool(done[b - 1]) or bool(done[a : b - 1].any()):
                raise DatasetError(
                    f"{_memmap_file(self.path, ('next', 'done'))}: episode {row['episode']} has "
                    "done flags away from its last step"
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
                per_key = entry.get("keys")  # written since the per-file checksums exist
                files = (
                    [
                        _memmap_file(self.path, tuple(k.split("/")))
                        for k, v in key_checksums(self.storage[a:b]).items()
                        if per_key.get(k) != v
                    ]
                    if isinstance(per_key, dict)
                    else [f"one of the memmaps in {self.path / 'storage'}"]
                )
                raise DatasetError(
                    f"{', '.join(files)}: steps [{a}, {b}) do not match their checksum; the "
                    "stored data was modified or is corrupt"
                )
            covered = b
        if covered != len(self):
            raise DatasetError(
                f"{self.path}: checksums cover {covered} of {len(self)} committed steps"
            )
