"""One command-line dialect: ``key=value`` (``torchrl_flowvla.cli``) in the module CLIs,
``scripts/`` and ``benchmarks/``, as the Hydra recipes take it."""

from __future__ import annotations

from pathlib import Path

import pytest

from torchrl_flowvla.cli import REQUIRED, script_options

ROOT = Path(__file__).resolve().parents[1]
OPTIONS = {"data": REQUIRED, "steps": 40, "lr": 1e-3, "suites": ["object"], "out": None}


def test_script_options_parse_typed_values_over_the_defaults():
    args = script_options(OPTIONS, argv=["data=/tmp/d", "steps=7", "lr=1", "suites=[goal,long]"])
    assert (args.data, args.steps, args.lr, args.suites, args.out) == (
        "/tmp/d", 7, 1.0, ["goal", "long"], None,
    )  # fmt: skip
    assert isinstance(args.lr, float)
    assert script_options(OPTIONS, argv=["data=x", "suites=goal"]).suites == ["goal"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["steps=3"], r"data=\.\.\. is required"),
        (["data=x", "stepz=3"], r"unknown option\(s\) \['stepz'\]"),
        (["data=x", "steps=many"], "steps must be a int, got 'many'"),
        (["data=x", "steps=true"], "steps must be a int, got True"),
        (
            ["data=x", "--steps", "3"],
            r"unknown option\(s\) \['--steps', '3'\]: arguments are key=value",
        ),
    ],
)
def test_script_options_refuse_bad_input_by_name(argv, message):
    with pytest.raises(SystemExit, match=message):
        script_options(OPTIONS, argv=argv)


def test_script_options_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as exit_:
        script_options(OPTIONS, "A benchmark.", argv=["help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "A benchmark." in out and "data=REQUIRED" in out and "steps=40" in out


def test_no_script_or_benchmark_has_a_dialect_of_its_own():
    files = sorted((ROOT / "scripts").glob("*.py")) + sorted((ROOT / "benchmarks").glob("*.py"))
    assert files
    own = [f.name for f in files if "argparse" in f.read_text()]
    assert own == []
