"""The benchmark's suite versions: version 1 (the object suite permutes six slots, as every
result before version 2 was measured) and version 2 (the object suite as LIBERO-Object
builds it: one fixed layout per task)."""

import hashlib
import json
import re

import numpy as np
import pytest

from torchrl_flowvla.envs import TabletopEnv
from torchrl_flowvla.envs.perturbations import (
    PERTURBATIONS,
    ROBUSTNESS_PROBES,
    check_perturbation,
    make_variant,
)
from torchrl_flowvla.envs.suites import (
    OBJECT_SLOTS,
    SUITE_VERSION,
    SUITE_VERSIONS,
    SUITES,
    get_task,
    make_init_states,
    resolve_suite_version,
    suite_tasks,
)
from torchrl_flowvla.evaluation.config import EvalConfig

#: every task's 50 eval and 50 demo init states at version 1, as the code before versions
#: wrote them (checked against its commit, e7c0467): the states every committed result used
V1_INIT_STATES_DIGEST = "886a2c0d3161471c"


def _states_digest(version: int) -> str:
    h = hashlib.blake2b(digest_size=8)
    for suite in SUITES:
        for spec in suite_tasks(suite, version):
            for salt in ("", "demo"):
                h.update(np.ascontiguousarray(make_init_states(spec, 50, salt=salt)).tobytes())
    return h.hexdigest()


def test_version_1_init_states_are_the_committed_ones():
    assert _states_digest(1) == V1_INIT_STATES_DIGEST
    assert _states_digest(2) != V1_INIT_STATES_DIGEST  # the object suite moved


def test_only_the_object_suite_differs_between_versions():
    for suite in ("spatial", "goal", "long"):
        for a, b in zip(suite_tasks(suite, 1), suite_tasks(suite, 2), strict=True):
            assert a == b
            np.testing.assert_array_equal(make_init_states(a), make_init_states(b))
    for a, b in zip(suite_tasks("object", 1), suite_tasks("object", 2), strict=True):
        assert (a.instruction, a.objects, a.goals) == (b.instruction, b.objects, b.goals)


@pytest.mark.parametrize("salt", ["", "demo"])
def test_version_2_object_layouts_are_fixed_per_task_as_in_libero_object(salt):
    targets, spots = set(), None
    for spec in suite_tasks("object", 2):
        states = make_init_states(spec, 50, salt=salt)
        xy = states[:, : 4 * len(spec.objects)].reshape(50, -1, 4)[:, :, :2]
        spread = np.ptp(xy, axis=0)  # per object, per axis, over the 50 states
        assert spread.max() <= 0.02 + 1e-9, f"{spec.name}: spread {spread.max():.3f} m"
        nominal = np.asarray(spec.layout)
        np.testing.assert_allclose(xy.mean(0), nominal, atol=0.004)
        targets.add(tuple(nominal[0]))
        task_spots = {tuple(p) for p in nominal}
        spots = task_spots if spots is None else spots
        assert task_spots == spots  # every task's objects stand on the same shared spots
        assert task_spots <= set(OBJECT_SLOTS)
    assert len(targets) == 2  # the target stands at one of two places


def test_version_1_object_layouts_shuffle_over_six_slots():
    spec = get_task("object", 0, 1)
    xy = make_init_states(spec)[:, :2]
    assert np.ptp(xy, axis=0).max() > 0.3  # the target visits the slots across the table


def test_layout_shuffle_is_version_1_on_a_version_2_task():
    for k in range(10):
        v2 = make_variant(get_task("object", k, 2), "layout_shuffle")
        np.testing.assert_array_equal(v2.init_states, make_init_states(get_task("object", k, 1)))
    assert "layout_shuffle" in PERTURBATIONS and "layout_shuffle" not in ROBUSTNESS_PROBES
    with pytest.raises(ValueError, match="object suite only.*spatial/0"):
        check_perturbation(get_task("spatial", 0), "layout_shuffle")


def test_the_env_and_the_eval_config_take_a_version():
    env = TabletopEnv("object", 1, suite_version=1)
    np.testing.assert_array_equal(env.init_states, make_init_states(get_task("object", 1, 1)))
    env.close()
    env = TabletopEnv("object", 1)
    assert env.suite_version == SUITE_VERSION == 2
    np.testing.assert_array_equal(env.init_states, make_init_states(get_task("object", 1, 2)))
    env.close()
    for bad in (0, 3, True, "2"):
        with pytest.raises(
            ValueError,
            match=re.escape(f"suite_version must be one of {SUITE_VERSIONS}, got {bad!r}"),
        ):
            TabletopEnv("object", 1, suite_version=bad)
        with pytest.raises(ValueError, match="suite_version must be one of"):
            EvalConfig(suites=["object"], suite_version=bad)
    assert resolve_suite_version(None, 1, 2) == 1
    assert resolve_suite_version(None, None) == SUITE_VERSION


def test_a_cell_key_names_the_version_only_past_version_1():
    base = dict(suites=["object"], tasks=[0], init_states=2, fs=[1])
    v1 = EvalConfig(**base, suite_version=1).identity()
    assert "suite_version" not in v1  # every committed cell keeps its key
    assert EvalConfig(**base, suite_version=2).identity() == {**v1, "suite_version": 2}
    libero = EvalConfig(suites=["libero_spatial"], tasks=[0], init_states=1, fs=[1])
    assert "suite_version" not in libero.identity()


def test_the_demo_writer_records_the_version_past_1(tmp_path):
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos, dataset_suite_version
    from torchrl_flowvla.data.tabletop_demos import _config, write_demos

    assert "suite_version" not in _config(["goal"], [0], 1, 64, 0, suite_version=1)
    assert _config(["goal"], [0], 1, 64, 0, suite_version=2)["suite_version"] == 2
    assert dataset_suite_version(tmp_path / "none") is None
    out = tmp_path / "v2"
    write_demos(out, suites=["object"], tasks=[1], n_per_task=1, num_workers=1, progress=False)
    demos = TabletopDemos(out)
    assert demos.suite_version == dataset_suite_version(out) == 2
    state = make_init_states(get_task("object", 1, 2), 1, salt="demo")[0]
    first = demos.manifest["episodes"][0]
    assert first["init_index"] == 0
    # the episode started where version 2 puts the target: its spot, not a shuffled slot
    assert np.abs(state[:2] - np.asarray(get_task("object", 1, 2).layout[0])).max() <= 0.01
    with pytest.raises(ValueError, match="suite_version must be one of"):
        write_demos(tmp_path / "bad", suites=["object"], tasks=[1], n_per_task=1, suite_version=5)
    assert not (tmp_path / "bad").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["suite_version"] == 2


def test_the_recipe_refuses_demos_of_another_version(tmp_path):
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
    from torchrl_flowvla.experiments.tabletop import check_dataset, compose_config, eval_config
    from torchrl_flowvla.io import DatasetError

    demos = TabletopDemos.__new__(TabletopDemos)  # only the manifest that check_dataset reads
    demos.path = tmp_path
    demos.manifest = {
        "config": {"image_size": 64, "action_dim": 4, "n_per_task": 50, "suite_version": 2},
        "episodes": [{"suite": "object", "task": 0, "length": 100}],
    }
    cfg = compose_config("cpu", [f"data.path={tmp_path}", "data.suites=[object]", "data.tasks=[0]"])
    assert cfg.data.suite_version == 1  # the committed preset names version 1
    with pytest.raises(DatasetError, match="suite version 2 demos.*data.suite_version=1"):
        check_dataset(demos, cfg)
    cfg.data.suite_version = None  # the dataset's own
    check_dataset(demos, cfg)
    cfg.closed_loop = {"init_states": 2, "fs": [1]}
    assert eval_config(cfg, 2).suite_version == 2
    cfg.closed_loop = {"init_states": 2, "fs": [1], "suite_version": 1}
    assert eval_config(cfg, 2).suite_version == 1  # a probe: another version than the demos'
    cfg40 = compose_config("cpu40", [f"data.path={tmp_path}"])
    assert cfg40.data.suite_version == 2 and eval_config(cfg40).suite_version == 2
    with pytest.raises(
        DatasetError, match="dart_noise=0.0, the config asks for data.dart_noise=0.1"
    ):
        check_dataset(demos, cfg40)  # cpu40 trains on DART demos; these are plain
