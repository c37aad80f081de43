"""Recorded episodes (data/recording.py) written as LeRobot v3.0 and read back, the
load-time camera resize, and the ``libero`` preset's config (its end-to-end run on real
LIBERO is tests/envs/test_libero.py's slow test, in .venv-libero)."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf
from torchrl.envs import StepCounter, TransformedEnv

pytest.importorskip("datasets")
pytest.importorskip("av")

from torchrl_flowvla.data.lerobot_format import LeRobotDemos, resize_frames  # noqa: E402
from torchrl_flowvla.data.lerobot_v3 import export_lerobot_v3  # noqa: E402
from torchrl_flowvla.data.recording import record_episodes  # noqa: E402
from torchrl_flowvla.envs import TabletopEnv  # noqa: E402
from torchrl_flowvla.experiments import tabletop  # noqa: E402

S = 32


def _make(suite, task, init):
    env = TabletopEnv(suite, task, image_size=S, init_state_mode="fixed",
                      init_state_index=init, max_steps=12)  # fmt: skip
    return TransformedEnv(env, StepCounter())


def _random(td):
    k = int(td.get("step_count").reshape(-1)[0])
    return td.set("action", torch.rand(4, generator=torch.Generator().manual_seed(k)) * 2 - 1)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    jobs = [("goal", 6, 0), ("goal", 6, 1), ("goal", 8, 0), ("goal", 8, 1)]
    rec = record_episodes(_make, jobs, _random, max_steps=12)
    root = export_lerobot_v3(rec, tmp_path_factory.mktemp("rec") / "v3")
    return rec, root


def test_recorded_episodes_have_the_demos_layout(recorded):
    rec, _ = recorded
    assert rec.manifest["config"] == {"format": "recorded", "robot_type": "unknown",
                                      "image_size": S, "state_dim": 8, "action_dim": 4}  # fmt: skip
    rows = rec.manifest["episodes"]
    assert [(r["suite"], r["task"], r["task_id"], r["init_index"]) for r in rows] == [
        ("goal", 6, 0, 0), ("goal", 6, 0, 1), ("goal", 8, 1, 0), ("goal", 8, 1, 1)]  # fmt: skip
    assert [r["start"] for r in rows] == [0, 12, 24, 36]  # 12 steps each: none succeeds
    assert len(rec) == sum(r["length"] for r in rows) == rec.manifest["committed_steps"]
    assert rec.instruction(0) == "push the yellow block onto the green mat"
    s = rec.storage
    assert s.get(("observation", "image")).shape == (len(rec), 3, S, S)
    assert s.get("step").tolist()[: rows[0]["length"]] == list(range(rows[0]["length"]))
    # the same seeded policy and init state: the first two episodes' first actions agree
    assert torch.equal(s.get("action")[0], s.get("action")[rows[0]["length"]])
    assert s.get(("next", "done"))[rows[0]["length"] - 1].item()


def test_a_recording_reads_back_from_v3_and_resizes_at_load(recorded):
    rec, root = recorded
    back = LeRobotDemos(root, key_map="openpi_libero", action_dim=4)
    a, b = rec.storage, back.storage[:]
    for key in ("action", ("observation", "state"), "episode", "task_id", "init_index"):
        assert torch.equal(a.get(key), b.get(key)), key
    assert back.manifest["instructions"] == rec.manifest["instructions"]
    small = LeRobotDemos(root, action_dim=4, image_size=16)
    assert small.manifest["config"]["image_size"] == 16
    for cam in ("image", "wrist_image"):
        frames = small.storage[:].get(("observation", cam))
        assert frames.shape == (len(rec), 3, 16, 16) and frames.dtype == torch.uint8
        assert torch.equal(frames, resize_frames(b.get(("observation", cam)), 16))
    with pytest.raises(ValueError, match="image_size must be an integer >= 1 or None, got 0"):
        LeRobotDemos(root, image_size=0)


def test_record_episodes_refuses_bad_input():
    with pytest.raises(ValueError, match="jobs is empty"):
        record_episodes(_make, [], _random, max_steps=4)
    with pytest.raises(ValueError, match="max_steps must be an integer >= 1, got 0"):
        record_episodes(_make, [("goal", 6, 0)], _random, max_steps=0)


def test_the_libero_preset_names_openpis_transforms(tmp_path):
    cfg = tabletop.compose_config("libero", values={"data.path": str(tmp_path)})
    assert (cfg.policy.H, cfg.closed_loop.replan, cfg.data.action_dim) == (10, 5, 7)
    assert cfg.data.key_map == "openpi_libero" and cfg.data.resize is True
    assert cfg.data.suites is None and cfg.data.tasks is None
    assert list(cfg.closed_loop.suites) == ["libero_spatial"]
    assert cfg.policy.model_action_dim == 32
    without_path = tabletop.compose_config("libero")
    with pytest.raises(ValueError, match="data.path is null: name the dataset's root"):
        tabletop.validate(without_path)


def test_every_episode_of_a_dataset_trains_when_suites_are_null(recorded, tmp_path):
    _, root = recorded
    cfg = tabletop.compose_config(
        "ci",
        values={"data.path": str(root), "data.suites": None, "data.tasks": None,
                "data.resize": True, "data.image_size": 16, "out_dir": str(tmp_path), "logger": "none", "closed_loop": None,
                "train.steps": 6, "train.warmup_steps": 2, "train.checkpoint_every": 6},
    )  # fmt: skip
    run = tabletop.train_policy(cfg)
    assert run.results["steps"] == 6
    assert run.results["train_episodes"] + run.results["heldout_episodes"] == 4
    assert (run.policy.config.action_dim, run.policy.config.image_size) == (4, 16)


def test_bad_task_selections_are_refused_before_any_work(recorded, tmp_path):
    _, root = recorded
    base = {"data.path": str(root), "out_dir": str(tmp_path)}
    cfg = tabletop.compose_config("ci", values={**base, "data.suites": None})
    with pytest.raises(ValueError, match="set both"):
        tabletop.validate(cfg)
    cfg = tabletop.compose_config("ci", values={**base, "data.suites": ["libero_spatial"],
                                                "data.tasks": [12]})  # fmt: skip
    with pytest.raises(ValueError, match="libero_spatial has tasks 0..9, got task 12"):
        tabletop.validate(cfg)
    cfg = tabletop.compose_config("ci", values={"data.resize": True, "out_dir": str(tmp_path)})
    with pytest.raises(ValueError, match="data.resize=true resizes a LeRobot dataset"):
        tabletop.validate(cfg)
    cfg = tabletop.compose_config("ci", values={**base, "data.suites": None, "data.tasks": None})
    with pytest.raises(ValueError, match="closed_loop.suites and closed_loop.tasks must name"):
        tabletop.validate(cfg)
    assert OmegaConf.select(cfg, "closed_loop.suites") is None


def test_recorded_lerobot_and_tabletop_datasets_are_demo_sources(recorded):
    from torchrl_flowvla.data.source import DemoSource
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos

    rec, root = recorded
    back = LeRobotDemos(root, action_dim=4)
    assert isinstance(rec, DemoSource) and isinstance(back, DemoSource)
    assert issubclass(TabletopDemos, type(back).__mro__[1])  # the same DemoSourceMixin
    assert rec.num_episodes == back.num_episodes == 4 and len(rec) == len(back)
    a = rec.chunk_loader(4, 8, seed=0).sample()
    b = back.chunk_loader(4, 8, seed=0).sample()
    assert torch.equal(a.get("action"), b.get("action"))  # same steps, same draws
    assert set(rec.norm_stats) == {"action", "state"}
    assert rec.norm_stats["action"] == back.norm_stats["action"]
