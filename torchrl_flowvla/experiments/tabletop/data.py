"""The tabletop recipe's dataset: opened (and written when missing), checked against the
config, and the identity a run key records of it."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from torchrl_flowvla.data.lerobot_format import LeRobotDemos, is_lerobot_dataset
from torchrl_flowvla.data.source import DemoSource
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.data.tabletop_demos import write_demos
from torchrl_flowvla.envs.suites import resolve_suite_version
from torchrl_flowvla.experiments.tabletop.config import trained_tasks
from torchrl_flowvla.io import (
    DatasetError,
)


# -- the data --------------------------------------------------------------------------------
def open_demos(cfg: DictConfig, *, write: bool = True) -> DemoSource:
    """The dataset: a LeRobot-format root (``meta/info.json``, columns mapped by
    ``data.key_map``), or the tabletop demos, written first with the expert writer when they
    are missing (``data.write_if_missing`` and ``write``)."""
    path = Path(cfg.data.path)
    if is_lerobot_dataset(path):
        key_map = cfg.data.get("key_map")  # a name of KEY_MAPS, or column -> canonical key
        if key_map is not None and not isinstance(key_map, str):
            key_map = OmegaConf.to_container(key_map, resolve=True)
        return LeRobotDemos(
            path,
            key_map=key_map,
            action_dim=int(cfg.data.action_dim),
            image_size=int(cfg.data.image_size) if cfg.data.get("resize") else None,
        )
    if not (path / "manifest.json").exists():
        if cfg.data.suites is None:
            raise DatasetError(
                f"no dataset at {path}, and data.suites is null (every episode of a dataset "
                "that must exist): point data.path at a dataset, or name data.suites/tasks"
            )
        if not (cfg.data.write_if_missing and write):
            raise DatasetError(
                f"no dataset at {path}; write it with: python -m "
                f"torchrl_flowvla.data.tabletop_demos out={path} n={cfg.data.n_per_task}"
            )
        write_demos(
            path,
            suites=list(cfg.data.suites),
            tasks=[int(t) for t in cfg.data.tasks],
            n_per_task=int(cfg.data.n_per_task),
            suite_version=resolve_suite_version(cfg.data.get("suite_version")),
            dart_noise=float(cfg.data.get("dart_noise") or 0.0),
        )
    return TabletopDemos(path)


def check_dataset(demos: DemoSource, cfg: DictConfig) -> None:
    """The dataset must hold the asked suites/tasks; its widths come into the policy config."""
    data_cfg = demos.manifest["config"]
    for name in ("image_size", "action_dim"):
        if int(data_cfg[name]) != int(cfg.data[name]):
            raise DatasetError(
                f"{demos.path} has {name}={data_cfg[name]}, the config asks for "
                f"data.{name}={cfg.data[name]}"
            )
    want_version = cfg.data.get("suite_version")
    if isinstance(demos, TabletopDemos) and want_version is not None:
        if demos.suite_version != int(want_version):
            raise DatasetError(
                f"{demos.path} holds suite version {demos.suite_version} demos, the config "
                f"asks for data.suite_version={want_version}: write that set (python -m "
                f"torchrl_flowvla.data.tabletop_demos out=DIR suite_version={want_version}) "
                "or set data.suite_version=null (the dataset's own)"
            )
    want_dart = cfg.data.get("dart_noise")
    have_dart = float(data_cfg.get("dart_noise", 0.0))
    if isinstance(demos, TabletopDemos) and want_dart is not None and have_dart != want_dart:
        raise DatasetError(
            f"{demos.path} holds demos written with dart_noise="
            f"{data_cfg.get('dart_noise', 0.0)}, the config asks for data.dart_noise={want_dart}"
        )
    if isinstance(demos, TabletopDemos) and int(data_cfg["n_per_task"]) != int(cfg.data.n_per_task):
        raise DatasetError(
            f"{demos.path} holds {data_cfg['n_per_task']} demos per task, the config asks for "
            f"data.n_per_task={cfg.data.n_per_task}: write that set (python -m "
            f"torchrl_flowvla.data.tabletop_demos out=DIR n={cfg.data.n_per_task}) and "
            "point data.path at it"
        )
    have = {(e["suite"], e["task"]) for e in demos.manifest["episodes"]}
    want = set(trained_tasks(cfg) or have)
    missing = sorted(want - have)
    if missing:
        raise DatasetError(f"{demos.path} holds no episodes of {missing[:5]} (data.suites/tasks)")
    lengths = [
        e["length"]
        for e in demos.manifest["episodes"]
        if (e["suite"], e["task"]) in want and "length" in e
    ]
    if lengths and int(cfg.policy.H) > min(lengths):
        raise DatasetError(
            f"policy.H={cfg.policy.H} is longer than the shortest episode ({min(lengths)} "
            f"steps) of data.suites/tasks in {demos.path}: the dataset cannot supply a full "
            "chunk of every episode; lower policy.H or choose longer tasks"
        )


def dataset_identity(demos: DemoSource) -> dict:
    """What a run key records of its dataset: its step count and its writer's config."""
    return {"committed_steps": len(demos), **demos.manifest["config"]}
