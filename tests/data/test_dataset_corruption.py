"""Generated corruption of every file of a tabletop dataset (issue 35, section 2): bytes
truncated, zeroed or flipped at a drawn offset of a drawn file, the cases generated, seeded
and shrunk by hypothesis. Each case either loads (``TabletopDemos(path, verify=True)``,
what a training reads before its first step) exactly the original steps, manifest and norm
stats, because the bytes were unused, or raises a :class:`DatasetError` that names the
corrupted file; never another exception and never a silently different tensor.

The default suite runs ``CASES`` cases; ``-m slow`` runs ``SLOW_CASES``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("hypothesis")

import torch  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from torchrl_flowvla.data.tabletop_dataset import TabletopDemos  # noqa: E402
from torchrl_flowvla.data.tabletop_demos import write_demos  # noqa: E402
from torchrl_flowvla.io import DatasetError  # noqa: E402

CASES, SLOW_CASES = 150, 2000
OPS = ("truncate", "zero", "flip")


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    root = tmp_path_factory.mktemp("corrupt") / "demos"
    write_demos(root, suites=["goal"], tasks=[8], n_per_task=2, progress=False, num_workers=1)
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    return root, files, snapshot(TabletopDemos(root, verify=True))


def snapshot(demos: TabletopDemos):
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


def check_cases(original, work: Path, examples: int) -> dict:
    root, files, base = original
    seen = {"identical": 0, "refused": 0}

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
        corrupt(work / file, op, where, span, bit)
        try:
            loaded = TabletopDemos(work, verify=True)
        except DatasetError as err:
            assert str(work / file) in str(err), (file, op, str(err))  # names the file
            seen["refused"] += 1
            return
        assert identical(snapshot(loaded), base), f"{file} {op}: loaded different data"
        seen["identical"] += 1

    case()
    return seen


def test_a_corrupted_file_is_named_or_its_bytes_were_unused(original, tmp_path):
    seen = check_cases(original, tmp_path / "work", CASES)
    assert seen["refused"] > seen["identical"] > 0  # both outcomes occur


@pytest.mark.slow
def test_two_thousand_corrupted_files(original, tmp_path):
    seen = check_cases(original, tmp_path / "work", SLOW_CASES)
    print(f"\n{SLOW_CASES} cases: {seen}")
