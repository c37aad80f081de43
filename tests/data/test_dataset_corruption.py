"""Generated corruption of every file of a dataset (issue 35, section 2): a tabletop set,
and the LeRobot v2.0, v2.1 and v3.0 layouts this package exports; bytes truncated, zeroed
or flipped at a drawn offset of a drawn file, the cases generated, seeded and shrunk by
hypothesis. Each case either loads (``verify=True``: what a training checks before its
first step) exactly the original steps, manifest and norm stats, because the bytes were
unused, or raises a :class:`DatasetError` that names the corrupted file; never another
exception and never a silently different tensor.

The default suite runs ``CASES`` cases per format; ``-m slow`` runs ``SLOW_CASES`` in all."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("hypothesis")

import torch  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from torchrl_flowvla.data.export_seal import SEAL  # noqa: E402
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos  # noqa: E402
from torchrl_flowvla.data.tabletop_demos import write_demos  # noqa: E402
from torchrl_flowvla.io import DatasetError  # noqa: E402

CASES, SLOW_CASES = 60, 2000
#: the slow run's share per format: the tabletop set, then each LeRobot layout
SLOW_SHARE = {"tabletop": 800, "v2.0": 400, "v2.1": 400, "v3.0": 400}
OPS = ("truncate", "zero", "flip")


FORMATS = ("tabletop", "v2.0", "v2.1", "v3.0")


@pytest.fixture(scope="module")
def demos_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("corrupt") / "demos"
    write_demos(root, suites=["goal"], tasks=[8], n_per_task=2, progress=False, num_workers=1)
    return root


def load(fmt: str, root: Path):
    if fmt == "tabletop":
        return TabletopDemos(root, verify=True)
    from torchrl_flowvla.data.lerobot_format import LeRobotDemos

    return LeRobotDemos(root, verify=True)


def export(fmt: str, demos_root: Path, root: Path) -> Path:
    """``demos_root`` in format ``fmt``: v2.0 is the v2.1 export labelled v2.0 (the reader
    takes both alike; LeRobot's v2.1 added per-episode stats, which neither writes)."""
    if fmt == "tabletop":
        return demos_root
    pytest.importorskip("datasets")
    from torchrl_flowvla.data.export_seal import write_seal
    from torchrl_flowvla.data.lerobot_export import export_lerobot

    demos = TabletopDemos(demos_root)
    if fmt == "v3.0":
        pytest.importorskip("av")
        from torchrl_flowvla.data.lerobot_v3 import export_lerobot_v3

        return export_lerobot_v3(demos, root)
    export_lerobot(demos, root)
    if fmt == "v2.0":
        info = json.loads((root / "meta" / "info.json").read_text())
        (root / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v2.0"}))
        write_seal(root)
    return root


@pytest.fixture(scope="module", params=FORMATS)
def original(request, demos_root, tmp_path_factory):
    fmt = request.param
    root = export(fmt, demos_root, tmp_path_factory.mktemp(fmt.replace(".", "")) / "set")
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    return fmt, root, files, snapshot(load(fmt, root))


def snapshot(demos):
    data = demos.storage[: len(demos)]
    tensors = {str(k): data.get(k).clone() for k in data.keys(True, True)}
    return tensors, json.dumps(demos.manifest, sort_keys=True), json.dumps(demos.norm_stats)


def identical(a, b) -> bool:
    return (
        a[1:] == b[1:]
        and a[0].keys() == b[0].keys()
        and all(torch.equal(a[0][k], b[0][k]) for k in a[0])
    )


def corrupt(file: Path, op: str, where: float, span: int, bit: int) -> None:
    raw = bytearray(file.read_bytes())
    if not raw:
        return
    at = min(int(where * len(raw)), len(raw) - 1)
    if op == "truncate":
        raw = raw[:at]
    elif op == "zero":
        raw[at : at + span] = bytes(len(raw[at : at + span]))
    else:
        raw[at] ^= 1 << bit
    file.write_bytes(bytes(raw))


def check_cases(original, work: Path, examples: int, *, foreign: bool = False) -> dict:
    """``foreign``: the LeRobot set without its seal (as LeRobot's own datasets come): a
    DatasetError or a load, never another exception; the loads that differ are counted
    (nothing records those bytes, so nothing can catch them)."""
    fmt, root, files, base = original
    seen = {"identical": 0, "refused": 0, "different": 0}
    if foreign:
        files = [f for f in files if f != SEAL]

    @settings(
        max_examples=examples,
        derandomize=True,  # seeded: the same cases on every run
        database=None,
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )
    @given(
        file=st.sampled_from(files),
        op=st.sampled_from(OPS),
        where=st.floats(0, 1, exclude_max=True),
        span=st.integers(1, 64),
        bit=st.integers(0, 7),
    )
    def case(file, op, where, span, bit):
        if work.exists():
            shutil.rmtree(work)
        shutil.copytree(root, work)
        if foreign:
            (work / SEAL).unlink(missing_ok=True)
        corrupt(work / file, op, where, span, bit)
        try:
            loaded = load(fmt, work)
        except DatasetError as err:
            if not foreign:
                assert str(work / file) in str(err), (file, op, str(err))  # names the file
            seen["refused"] += 1
            return
        if foreign and not identical(snapshot(loaded), base):
            seen["different"] += 1
            return
        assert identical(snapshot(loaded), base), f"{file} {op}: loaded different data"
        seen["identical"] += 1

    case()
    return seen


def test_a_corrupted_file_is_named_or_its_bytes_were_unused(original, tmp_path):
    seen = check_cases(original, tmp_path / "work", CASES)
    assert seen["refused"] > 0 and seen["refused"] + seen["identical"] == CASES


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_a_foreign_lerobot_set_raises_only_dataset_errors(fmt, demos_root, tmp_path):
    """Without the seal (LeRobot's own datasets): never an exception but a DatasetError; the
    count of silently different loads is the open row of docs/reliability.md."""
    root = export(fmt, demos_root, tmp_path / "set")
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    (root / SEAL).unlink()
    base = snapshot(load(fmt, root))
    seen = check_cases((fmt, root, files, base), tmp_path / "work", 300, foreign=True)
    print(f"\nforeign {fmt}: 300 cases: {seen}")


@pytest.mark.slow
def test_two_thousand_corrupted_files(original, tmp_path):
    cases = SLOW_SHARE[original[0]]
    seen = check_cases(original, tmp_path / "work", cases)
    print(f"\n{original[0]}: {cases} cases: {seen}")
