"""Golden references of the default path (tests/golden/default_path.json, written by
``python tests/golden/golden.py``): a seeded default policy's parameters, its loss on a
fixed batch, the chunk loader's first batch and a ci-preset training's logged losses. The levers' "off is bit-identical" tests
compare two objects built by today's code; these compare today's code with the committed
file, so a change that moves the default path (one more random draw in an encoder's
constructor, a reordered loader draw) fails here until a commit regenerates the file and
says why."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

HERE = Path(__file__).parents[1] / "golden"
_spec = importlib.util.spec_from_file_location("golden", HERE / "golden.py")
golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden)
EXPECTED = json.loads((HERE / "default_path.json").read_text())


def test_the_default_policy_initializes_as_committed():
    record = golden.policy_record()
    assert record["parameters"] == EXPECTED["parameters"]
    assert record["parameter_digest"] == EXPECTED["parameter_digest"]


def test_the_default_loss_on_a_fixed_batch_is_as_committed():
    # a tolerance, not bits: matmul blocking varies with the thread count
    assert golden.policy_record()["loss_flow"] == pytest.approx(EXPECTED["loss_flow"], rel=1e-5)


def test_the_loaders_first_batch_is_as_committed(tmp_path):
    golden.write_golden_demos(tmp_path / "demos")
    record = golden.loader_record(tmp_path / "demos")["first_batch"]
    want = EXPECTED["first_batch"]
    assert record["episode_step"] == want["episode_step"]
    assert record["actions_digest"] == want["actions_digest"]
    assert record["state_sum"] == pytest.approx(want["state_sum"], abs=1e-4)


def test_a_ci_training_logs_the_committed_losses(tmp_path):
    record = golden.training_record(tmp_path)["ci_training"]
    want = EXPECTED["ci_training"]
    assert record["run"] == want["run"]  # the run key: the config's identity
    assert [h["step"] for h in record["history"]] == [h["step"] for h in want["history"]]
    for got, exp in zip(record["history"], want["history"], strict=True):
        assert got["loss"] == pytest.approx(exp["loss"], rel=1e-4), got["step"]
        assert got["grad_norm"] == pytest.approx(exp["grad_norm"], rel=1e-4), got["step"]
