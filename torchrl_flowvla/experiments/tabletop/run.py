"""A trained tabletop run: :func:`train_policy` trains it, resumes it or reads it from its
cache (``out_dir/runs/<run_key>/``), and :class:`TrainedRun` holds it."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig

from torchrl_flowvla.components import velocity_profile
from torchrl_flowvla.components.encoders import TaskTokenizer, WordTokenizer
from torchrl_flowvla.data.chunk_loader import LOADER_OPTIONS, split_episodes
from torchrl_flowvla.experiments.recipe import Run, start_run
from torchrl_flowvla.experiments.tabletop.config import (
    NAME,
    policy_config,
    say,
    trained_tasks,
    trainer_config,
    validate,
)
from torchrl_flowvla.experiments.tabletop.data import check_dataset, dataset_identity, open_demos
from torchrl_flowvla.experiments.tabletop.keys import run_key
from torchrl_flowvla.io import (
    DatasetError,
    atomic_write_text,
    result_row,
    write_json,
)
from torchrl_flowvla.policies import FlowVLAPolicy
from torchrl_flowvla.policies.modules import SchemaError
from torchrl_flowvla.training.records import environment_record
from torchrl_flowvla.training.trainer import Trainer


# -- a trained run ---------------------------------------------------------------------------
@dataclasses.dataclass
class TrainedRun:
    """A finished training: its key and folder, the EMA policy, its ``results.json`` and the
    summary's lines (the run's part of ``summary.md``)."""

    key: str
    run_dir: Path
    out_dir: Path
    policy: FlowVLAPolicy
    results: dict
    lines: list[str]
    cached: bool
    run: Run
    #: the benchmark version of its demos (1 for a LeRobot dataset: no tabletop suite)
    suite_version: int = 1

    @property
    def schedule(self) -> str:
        return self.policy.config.schedule

    def write_results(self) -> None:
        write_json(self.run_dir / "results.json", self.results)
        write_json(self.out_dir / "results.json", self.results)

    def write_summary(self, lines: Sequence[str] | None = None) -> str:
        text = "\n".join(self.lines if lines is None else lines)
        atomic_write_text(self.run_dir / "summary.md", text)
        atomic_write_text(self.out_dir / "summary.md", text)
        return text


def finished_run_dir(cfg: DictConfig) -> Path | None:
    """The folder of ``cfg``'s finished run when it is cached (policy.pt and a complete
    results.json), found without building or training anything; None otherwise (no dataset
    yet included)."""
    try:
        demos = open_demos(cfg, write=False)
        key = run_key(cfg, dataset_identity(demos))
    except (DatasetError, OSError, ValueError):
        return None
    run_dir = Path(cfg.out_dir) / "runs" / key
    try:
        results = json.loads((run_dir / "results.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    done = results.get("steps") == int(cfg.train.steps) and "train_summary" in results
    return run_dir if done and (run_dir / "policy.pt").exists() else None


def _load_finished(run_dir: Path, cfg: DictConfig, policy_cfg, device):
    """``(ema_policy, results)`` of a finished run, or None (not finished, or a corrupt
    cached policy, which is moved aside)."""
    path = run_dir / "results.json"
    if not (cfg.resume and path.exists() and (run_dir / "policy.pt").exists()):
        return None
    results = json.loads(path.read_text())
    if results.get("steps") != int(cfg.train.steps) or "train_summary" not in results:
        return None
    try:
        policy = FlowVLAPolicy.from_checkpoint(
            run_dir / "policy.pt", expect=policy_cfg, device=device
        )
    except SchemaError as err:  # a corrupt or foreign cached policy: refused and recomputed
        aside = run_dir / "policy.pt.corrupt"
        os.replace(run_dir / "policy.pt", aside)
        say(f"cached policy refused ({err}); moved to {aside}, recomputing")
        return None
    return policy, results


def _param_groups(policy: FlowVLAPolicy, mult: float) -> list[dict]:
    """The condition encoders at the backbone multiplier, the action head at 1."""
    return [
        {"params": list(policy.encoder.parameters()), "lr_mult": mult, "name": "encoders"},
        {"params": list(policy.head.parameters()), "lr_mult": 1.0, "name": "head"},
    ]


def _write_figures(run_dir: Path, history: list[dict], profile: dict, schedule: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_flowvla.evaluation.figures import plot_velocity_profiles
    from torchrl_flowvla.io import save_figure

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([h["step"] for h in history], [h["loss"] for h in history])
    ax.set_xlabel("step")
    ax.set_ylabel("training v-MSE (loss_flow)")
    ax.set_yscale("log")
    ax.set_title(f"training curve, {schedule}")
    fig.tight_layout()
    save_figure(fig, run_dir / "figure_training.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    plot_velocity_profiles(ax, [(schedule, profile["t"], profile["v_mse"], profile["sem"])])
    fig.tight_layout()
    save_figure(fig, run_dir / "figure_profile.png", dpi=120)
    plt.close(fig)


def _train_and_profile(cfg, run: Run, demos, policy, policy_cfg, key, run_dir, train_eps, held_eps):
    """Trains (resuming from the last checkpoint), saves the EMA weights, measures the
    held-out profile and writes the run's results and figures. None when stopped early."""
    device, start = run.device, run.start
    if callable(getattr(demos, "verify", None)):  # every stored byte, before the first step
        demos.verify()
    source = demos.chunk_loader(
        policy_cfg.H,
        int(cfg.train.batch_size),
        seed=int(cfg.train.seed),
        episodes=train_eps,
        privileged_targets=policy_cfg.aux_target_weight > 0,
        **{k: cfg.data[k] for k in LOADER_OPTIONS},
    )
    trainer = Trainer(
        policy.loss_module(),
        _param_groups(policy, float(cfg.train.backbone_lr_mult)),
        source,
        trainer_config(cfg),
        model=policy,
        out_dir=run_dir,
        logger=run.logger,
        extra={"policy": policy_cfg.to_dict(), "run": key},
        device=device,
        prefetch=bool(cfg.train.prefetch),
    )
    if cfg.resume and (run_dir / "checkpoints" / "last").exists():
        say(f"resuming from step {trainer.resume()}")
    trainer.fit(stop_after=cfg.train.stop_after)
    if trainer.step < trainer.config.steps:
        say(f"stopped at step {trainer.step}; rerun to resume")
        return None
    ema_policy = trainer.inference_model()
    ema_policy.save(run_dir / "policy.pt")

    # the held-out fixed-time v-MSE profile of the inference (EMA) weights
    t_grid = torch.linspace(0, 1, int(cfg.eval.t_points))
    held = demos.chunk_loader(
        ema_policy.config.H,
        int(cfg.eval.heldout_samples),
        seed=int(cfg.train.seed) + 99,
        episodes=held_eps,
    ).sample()
    profile = velocity_profile(
        ema_policy.loss_module(),
        held.to(device),
        t_grid,
        batch_size=128,
        generator=torch.Generator().manual_seed(7),
    )
    schedule = policy_cfg.schedule
    rows = [
        result_row(
            NAME,
            "heldout_v_mse",
            float(v),
            t=float(t),
            sem=float(s),
            schedule=schedule,
            seed=int(cfg.train.seed),
            H=policy_cfg.H,
            fs=None,
            r=None,
        )
        for t, v, s in zip(profile["t"], profile["v_mse"], profile["sem"], strict=True)
    ]
    history = trainer.history
    results = {
        "recipe": NAME,
        "preset": run.preset,
        "run": key,
        "schedule": schedule,
        "params": policy.num_parameters(),
        "steps": trainer.step,
        "train_episodes": len(train_eps),
        "heldout_episodes": len(held_eps),
        # the benchmark version of its demos, past version 1 (so earlier results keep bytes)
        **(
            {"suite_version": demos.suite_version}
            if getattr(demos, "suite_version", 1) != 1
            else {}
        ),
        "wall_seconds": round(time.time() - start, 1),
        "train_seconds": round(trainer.train_seconds, 1),  # over every resume of the run
        **environment_record(),  # threads and versions: the weights depend on them
        "history": history,
        "rows": rows,
    }
    write_json(run_dir / "results.json", results)
    write_json(run.out_dir / "results.json", results)
    _write_figures(run_dir, history, profile, schedule)
    results["train_summary"] = "\n".join(_profile_lines(cfg, results, policy, profile, history))
    write_json(run_dir / "results.json", results)
    write_json(run.out_dir / "results.json", results)
    return ema_policy, results


def _profile_lines(cfg, results: dict, policy, profile: dict, history: list[dict]) -> list[str]:
    v = profile["v_mse"]
    lines = [
        f"# {NAME}: {results['schedule']}, preset `{results['preset']}`",
        "",
        f"Run `{results['run']}`: {policy.num_parameters() / 1e6:.2f}M parameters, "
        f"{results['steps']} steps of batch {cfg.train.batch_size}, "
        f"{results['train_episodes']} training / {results['heldout_episodes']} held-out "
        f"episodes, wall time {results['wall_seconds']:.0f} s.",
        "",
        f"The run key names the config, not the weights: CPU training is not bit-identical "
        f"across thread counts and instruction sets, so these numbers hold for this machine "
        f"({results['threads']} torch thread(s), torch {results['versions']['torch']}, mujoco "
        f"{results['versions']['mujoco']}); compare runs by their paired tests, over seeds.",
        "",
        (
            "Our own encoders (per-camera CNNs, a word-level instruction encoder)."
            if policy.config.backbone == "cnn"
            else "The SigLIP + Gemma backbone (backbone=siglip_gemma)."
        ),
        "",
        "| t (paper) | tau = 1 - t (OpenPI) | held-out v-MSE | sem |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| {t:.2f} | {1 - t:.2f} | {m:.4f} | {s:.4f} |"
        for t, m, s in zip(profile["t"].tolist(), v.tolist(), profile["sem"].tolist(), strict=True)
    ]
    lowest = int(torch.argmin(v))
    lines += [
        "",
        f"Profile minimum at t = {float(profile['t'][lowest]):.2f}; v-MSE(0) / min = "
        f"{float(v[0] / v[lowest]):.2f} (the one-step readiness number).",
        "",
        f"Final training loss {history[-1]['loss']:.4f} (step {history[-1]['step']}).",
        "",
    ]
    return lines


def train_policy(cfg: DictConfig) -> TrainedRun | None:
    """Validates ``cfg``, opens (or writes) the data, then trains its policy, resumes it from
    its last checkpoint, or reads the finished run from its cache, and measures the held-out
    v-MSE profile of the EMA weights. None when ``train.stop_after`` stopped it early."""
    run = start_run(cfg, NAME, validate)
    demos = open_demos(cfg)
    check_dataset(demos, cfg)
    data_cfg = demos.manifest["config"]
    train_eps, held_eps = split_episodes(  # only the configured suites and tasks
        demos,
        float(cfg.data.holdout),
        seed=int(cfg.data.split_seed),
        tasks=trained_tasks(cfg),
    )
    instructions = sorted(set(demos.manifest["instructions"].values()))
    tokenizer = TaskTokenizer if cfg.policy.language_mode == "task" else WordTokenizer
    policy_cfg = policy_config(
        cfg,
        image_size=data_cfg["image_size"],
        action_dim=data_cfg["action_dim"],
        state_dim=data_cfg["state_dim"],
        vocab=tokenizer.build_vocab(instructions),
    )
    key = run_key(cfg, dataset_identity(demos))
    run_dir = run.out_dir / "runs" / key
    torch.manual_seed(int(cfg.train.seed))
    policy = FlowVLAPolicy(policy_cfg, norm_stats=demos.norm_stats, device=run.device)
    say(
        f"run {key}: {policy.num_parameters() / 1e6:.2f}M parameters, "
        f"{len(train_eps)} train / {len(held_eps)} held-out episodes -> {run_dir}"
    )
    finished = _load_finished(run_dir, cfg, policy_cfg, run.device)
    cached = finished is not None
    if cached:
        say(f"cached: run {key} finished; read from {run_dir}")
    else:
        finished = _train_and_profile(
            cfg, run, demos, policy, policy_cfg, key, run_dir, train_eps, held_eps
        )
        if finished is None:
            return None
    ema_policy, results = finished
    return TrainedRun(
        key=key,
        run_dir=run_dir,
        out_dir=run.out_dir,
        policy=ema_policy,
        results=results,
        lines=results["train_summary"].split("\n"),
        cached=cached,
        run=run,
        suite_version=getattr(demos, "suite_version", 1),
    )
