"""Train a one-step-capable FlowVLAPolicy on the tabletop demos (the paper's VLA recipe).

  1. the demo dataset (written first by the expert writer if it is missing);
  2. whole episodes held out per task; word vocabulary and norm stats from the data;
  3. a FlowVLAPolicy trained with the Trainer under any time schedule (EMA, warmup-cosine,
     clipping, checkpoints; a killed run resumes from its last checkpoint);
  4. the held-out fixed-time v-MSE profile of the EMA weights, summed over the supervised
     dims, in the paper's coordinate (t = 0 noise) with OpenPI's tau = 1 - t on a second axis;
  5. with ``closed_loop`` set, closed-loop success at each fs on the evaluation init states
     (never a demo's), the paired fs comparison, the per-query latency of each fs and a
     video of one success (the evaluator; cached and resumable per evaluation config).

Every run is cached under ``out_dir/runs/<config hash>/`` with its checkpoints and its
inference weights (``policy.pt``, the EMA), so a study that is killed resumes where it
stopped.

    python recipes/tabletop_vla/train.py preset=quick|ci|cpu|paper schedule=uniform out_dir=...
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import hydra
import matplotlib.pyplot as plt
import torch
from omegaconf import DictConfig, OmegaConf

import torchrl_flowvla  # noqa: F401  (sets MUJOCO_GL before torchrl imports mujoco)
from torchrl_flowvla.components import make_time_sampler, velocity_profile
from torchrl_flowvla.components.backbones import check_vlm_paths
from torchrl_flowvla.components.encoders import TaskTokenizer, WordTokenizer
from torchrl_flowvla.data.lerobot_format import LeRobotDemos, is_lerobot_dataset
from torchrl_flowvla.data.tabletop_demos import (
    DatasetError,
    TabletopDemos,
    split_episodes,
    write_demos,
)
from torchrl_flowvla.envs import get_task
from torchrl_flowvla.evaluation.closed_loop import (
    EvalConfig,
    Evaluator,
    probe_observation,
    query_latency,
    torch_threads,
)
from torchrl_flowvla.evaluation.figures import plot_velocity_profiles
from torchrl_flowvla.evaluation.tables import (
    paired_table,
    result_rows,
    schedule_table,
    write_report,
)
from torchrl_flowvla.io import (
    atomic_write_bytes,
    atomic_write_text,
    result_row,
    save_figure,
    write_json,
)
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
from torchrl_flowvla.policies.config import LEVER_DEFAULTS
from torchrl_flowvla.policies.flow_vla import SchemaError
from torchrl_flowvla.training.recipe import environment_record, start_run
from torchrl_flowvla.training.trainer import Trainer, TrainerConfig

#: the loader's augmentation fields (``data.*``) and their off values
LOADER_DEFAULTS = {"random_shift": 0, "color_jitter": 0.0}

TRAINER_FIELDS = (
    "steps",
    "lr",
    "final_lr",
    "warmup_steps",
    "backbone_lr_mult",
    "weight_decay",
    "clip_grad",
    "ema_decay",
    "grad_accum",
    "amp",
    "compile",
    "log_every",
    "checkpoint_every",
    "keep_last",
    "seed",
    "keep_every",
)


def trainer_config(cfg: DictConfig) -> TrainerConfig:
    return TrainerConfig(**{k: cfg.train[k] for k in TRAINER_FIELDS if k in cfg.train})


def policy_config(cfg: DictConfig, *, image_size: int, action_dim: int, state_dim: int, vocab):
    fields = OmegaConf.to_container(cfg.policy, resolve=True, throw_on_missing=True)
    return FlowVLAConfig(
        **fields,
        schedule=make_time_sampler(cfg.schedule).spec,
        image_size=image_size,
        action_dim=action_dim,
        state_dim=state_dim,
        vocab=tuple(vocab),
    )


def validate(cfg: DictConfig) -> None:
    """Fails before any work on a bad config value, naming it (importable for tests)."""
    make_time_sampler(cfg.schedule)
    trainer_config(cfg)
    policy_cfg = policy_config(cfg, image_size=64, action_dim=4, state_dim=8, vocab=("put",))
    if policy_cfg.backbone == "siglip_gemma":
        check_vlm_paths(policy_cfg.vlm)  # the local checkpoint and tokenizer, before any work
    for suite in cfg.data.suites:
        for task in cfg.data.tasks:
            get_task(suite, int(task))
    if int(cfg.train.batch_size) < 1:
        raise ValueError(f"train.batch_size must be >= 1, got {cfg.train.batch_size!r}")
    if int(cfg.eval.t_points) < 2 or int(cfg.eval.heldout_samples) < 1:
        raise ValueError("eval.t_points must be >= 2 and eval.heldout_samples >= 1")
    if not 0.0 < float(cfg.data.holdout) < 1.0:
        raise ValueError(f"data.holdout must be in (0, 1), got {cfg.data.holdout!r}")
    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={cfg.device!r} but CUDA is not available")
    if cfg.closed_loop is not None:
        eval_config(cfg).check_policy(
            FlowVLAPolicy(
                policy_config(cfg, image_size=64, action_dim=4, state_dim=8, vocab=("put",)),
                load_pretrained=False,
            )
        )


def eval_config(cfg: DictConfig) -> EvalConfig:
    """The closed-loop evaluation: the trained suites and tasks unless ``closed_loop`` names others."""
    c = cfg.closed_loop
    return EvalConfig(
        suites=list(c.suites if c.suites is not None else cfg.data.suites),
        tasks=[int(t) for t in (c.tasks if c.tasks is not None else cfg.data.tasks)],
        init_states=int(c.init_states),
        init_indices=None if c.get("init_indices") is None else [int(i) for i in c.init_indices],
        fs=[int(f) for f in c.fs],
        replan=int(c.replan),
        seed=int(c.seed),
        workers=int(c.workers),
        videos=int(c.videos),
        max_steps=None if c.get("max_steps") is None else int(c.max_steps),
    )


def eval_key(config: EvalConfig) -> str:
    return hashlib.sha256(json.dumps(config.identity(), sort_keys=True).encode()).hexdigest()[:12]


def open_demos(cfg: DictConfig) -> TabletopDemos | LeRobotDemos:
    """The dataset: a LeRobot-format root (``meta/info.json``, columns mapped by
    ``data.key_map``), or the tabletop demos, written first with the expert writer when they
    are missing."""
    path = Path(cfg.data.path)
    if is_lerobot_dataset(path):
        key_map = cfg.data.get("key_map")  # a name of KEY_MAPS, or column -> canonical key
        if key_map is not None and not isinstance(key_map, str):
            key_map = OmegaConf.to_container(key_map, resolve=True)
        return LeRobotDemos(path, key_map=key_map, action_dim=int(cfg.data.action_dim))
    if not (path / "manifest.json").exists():
        if not cfg.data.write_if_missing:
            raise DatasetError(
                f"no dataset at {path}; write it with: python -m "
                f"torchrl_flowvla.data.tabletop_demos --out {path} --n {cfg.data.n_per_task}"
            )
        write_demos(
            path,
            suites=list(cfg.data.suites),
            tasks=[int(t) for t in cfg.data.tasks],
            n_per_task=int(cfg.data.n_per_task),
        )
    return TabletopDemos(path)


def check_dataset(demos: TabletopDemos, cfg: DictConfig) -> None:
    """The dataset must hold the asked suites/tasks; its widths come into the policy config."""
    data_cfg = demos.manifest["config"]
    for name in ("image_size", "action_dim"):
        if int(data_cfg[name]) != int(cfg.data[name]):
            raise DatasetError(
                f"{demos.path} has {name}={data_cfg[name]}, the config asks for "
                f"data.{name}={cfg.data[name]}"
            )
    have = {(e["suite"], e["task"]) for e in demos.manifest["episodes"]}
    want = {(s, int(t)) for s in cfg.data.suites for t in cfg.data.tasks}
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


def run_key(cfg: DictConfig, dataset: dict) -> str:
    """Config hash of everything that changes the trained weights."""
    keep = {k: OmegaConf.to_container(cfg[k], resolve=True) for k in ("policy", "train", "data")}
    keep["schedule"] = make_time_sampler(cfg.schedule).spec
    keep["data"].pop("path")
    keep["data"].pop("write_if_missing")
    if keep["data"].get("key_map") is None:  # absent or null: hashes as before it existed
        keep["data"].pop("key_map", None)
    keep["data"].pop("image_size")
    keep["data"].pop("action_dim")
    keep["train"].pop("stop_after")
    keep["train"].pop("keep_every", None)  # which checkpoints stay on disk, not the weights
    # levers added later hash only when on, so every earlier run keeps its key
    for section, defaults in (("policy", LEVER_DEFAULTS), ("data", LOADER_DEFAULTS)):
        for name, off in defaults.items():
            if keep[section].get(name, off) == off:
                keep[section].pop(name, None)
    keep["dataset"] = dataset
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:12]


def param_groups(policy: FlowVLAPolicy, mult: float) -> list[dict]:
    """The condition encoders at the backbone multiplier, the action head at 1."""
    return [
        {"params": list(policy.encoder.parameters()), "lr_mult": mult, "name": "encoders"},
        {"params": list(policy.head.parameters()), "lr_mult": 1.0, "name": "head"},
    ]


def heldout_batch(demos, cfg, policy, episodes) -> object:
    loader = demos.chunk_loader(
        policy.config.H,
        int(cfg.eval.heldout_samples),
        seed=int(cfg.train.seed) + 99,
        episodes=episodes,
    )
    return loader.sample()


def write_figures(run_dir: Path, history: list[dict], profile: dict, schedule: str) -> None:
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


def load_finished_run(run_dir: Path, cfg: DictConfig, policy_cfg, device):
    """``(ema_policy, results, profile rows, summary lines)`` of a finished run, or None."""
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
        print(f"[tabletop_vla] cached policy refused ({err}); moved to {aside}, recomputing")
        return None
    rows = [r for r in results["rows"] if r["metric"] == "heldout_v_mse"]
    return policy, results, rows, results["train_summary"].split("\n")


def train_and_profile(cfg, run, demos, policy, policy_cfg, key, run_dir, train_eps, held_eps):
    """Steps 3-4: trains (resuming from the last checkpoint), saves the EMA weights, measures
    the held-out profile and writes the run's results and figures. None when stopped early."""
    preset, device, out_dir, start = run.preset, run.device, run.out_dir, run.start
    # 3. training (cached and resumable by config hash)
    loss = policy.loss_module()
    source = demos.chunk_loader(
        policy_cfg.H,
        int(cfg.train.batch_size),
        seed=int(cfg.train.seed),
        episodes=train_eps,
        random_shift=int(cfg.data.get("random_shift", 0)),
        color_jitter=float(cfg.data.get("color_jitter", 0.0)),
    )
    trainer = Trainer(
        loss,
        param_groups(policy, float(cfg.train.backbone_lr_mult)),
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
        print(f"[tabletop_vla] resuming from step {trainer.resume()}")
    trainer.fit(stop_after=cfg.train.stop_after)
    if trainer.step < trainer.config.steps:
        print(f"[tabletop_vla] stopped at step {trainer.step}; rerun to resume")
        return None
    ema_policy = trainer.inference_model()
    ema_policy.save(run_dir / "policy.pt")

    # 4. held-out fixed-time v-MSE profile of the inference (EMA) weights
    t_grid = torch.linspace(0, 1, int(cfg.eval.t_points))
    held = heldout_batch(demos, cfg, ema_policy, held_eps).to(device)
    profile = velocity_profile(
        ema_policy.loss_module(),
        held,
        t_grid,
        batch_size=128,
        generator=torch.Generator().manual_seed(7),
    )
    schedule = policy_cfg.schedule
    rows = [
        result_row(
            "tabletop_vla",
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
        "recipe": "tabletop_vla",
        "preset": preset,
        "run": key,
        "schedule": schedule,
        "params": policy.num_parameters(),
        "steps": trainer.step,
        "train_episodes": len(train_eps),
        "heldout_episodes": len(held_eps),
        "wall_seconds": round(time.time() - start, 1),
        "train_seconds": round(trainer.train_seconds, 1),  # over every resume of the run
        **environment_record(),  # threads and versions: the weights depend on them
        "history": history,
        "rows": rows,
    }
    write_json(run_dir / "results.json", results)
    write_json(out_dir / "results.json", results)
    write_figures(run_dir, history, profile, schedule)
    v = profile["v_mse"]
    lines = [
        f"# tabletop_vla: {schedule}, preset `{preset}`",
        "",
        f"Run `{key}`: {policy.num_parameters() / 1e6:.2f}M parameters, {trainer.step} steps of "
        f"batch {cfg.train.batch_size}, {len(train_eps)} training / {len(held_eps)} held-out "
        f"episodes, wall time {results['wall_seconds']:.0f} s.",
        "",
        f"The run key names the config, not the weights: CPU training is not bit-identical "
        f"across thread counts and instruction sets, so these numbers hold for this machine "
        f"({results['threads']} torch thread(s), torch {results['versions']['torch']}, mujoco "
        f"{results['versions']['mujoco']}); compare runs by their paired tests, over seeds.",
        "",
        (
            "Our own encoders (per-camera CNNs, a word-level instruction encoder)."
            if policy_cfg.backbone == "cnn"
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
    results["train_summary"] = "\n".join(lines)
    write_json(run_dir / "results.json", results)
    write_json(out_dir / "results.json", results)
    return ema_policy, results, rows, lines


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run = start_run(cfg, "tabletop_vla", validate)
    device, out_dir, start = run.device, run.out_dir, run.start

    # 1-2. data, held-out episodes, vocabulary and norm stats
    demos = open_demos(cfg)
    check_dataset(demos, cfg)
    data_cfg = demos.manifest["config"]
    train_eps, held_eps = split_episodes(  # only the configured suites and tasks
        demos,
        float(cfg.data.holdout),
        seed=int(cfg.data.split_seed),
        tasks=[(s, int(t)) for s in cfg.data.suites for t in cfg.data.tasks],
    )
    instructions = sorted(set(demos.manifest["instructions"].values()))
    policy_cfg = policy_config(
        cfg,
        image_size=data_cfg["image_size"],
        action_dim=data_cfg["action_dim"],
        state_dim=data_cfg["state_dim"],
        vocab=(TaskTokenizer if cfg.policy.language_mode == "task" else WordTokenizer).build_vocab(
            instructions
        ),
    )
    key = run_key(cfg, {"committed_steps": len(demos), **data_cfg})
    run_dir = out_dir / "runs" / key
    torch.manual_seed(int(cfg.train.seed))
    policy = FlowVLAPolicy(policy_cfg, norm_stats=demos.norm_stats, device=device)
    print(
        f"[tabletop_vla] run {key}: {policy.num_parameters() / 1e6:.2f}M parameters, "
        f"{len(train_eps)} train / {len(held_eps)} held-out episodes -> {run_dir}"
    )

    # 3-4. training (resumable by config hash) and the held-out v-MSE profile of the EMA
    # weights; a finished run is read back from its cache
    trained = load_finished_run(run_dir, cfg, policy_cfg, device)
    cached = trained is not None
    if trained is None:
        trained = train_and_profile(
            cfg, run, demos, policy, policy_cfg, key, run_dir, train_eps, held_eps
        )
        if trained is None:
            return
    else:
        print(f"[tabletop_vla] cached: run {key} finished; read from {run_dir}")
    ema_policy, results, rows, lines = trained
    schedule = policy_cfg.schedule

    # 5. closed-loop success at each fs, paired on the same init states and noise
    if cfg.closed_loop is not None:
        ev_cfg = eval_config(cfg)
        ev_dir = run_dir / "closed_loop" / eval_key(ev_cfg)
        print(f"[tabletop_vla] closed-loop evaluation -> {ev_dir}")
        episodes = Evaluator(ema_policy, ev_cfg, ev_dir, label={"schedule": schedule}).run()
        write_report(
            episodes,
            ev_dir,
            title=f"tabletop_vla closed loop: {schedule}",
            experiment="tabletop_vla",
        )
        probe = probe_observation(ema_policy, *ev_cfg.jobs()[0][:2]).to(device)
        with torch_threads(1):  # as the evaluator queries
            latency = {fs: query_latency(ema_policy, probe, fs) for fs in ev_cfg.fs}
        rows += result_rows(episodes, experiment="tabletop_vla")
        rows += [
            result_row(
                "tabletop_vla",
                "query_latency_ms",
                ms,
                schedule=schedule,
                fs=fs,
                r=ev_cfg.replan,
                H=policy_cfg.H,
                seed=ev_cfg.seed,
            )
            for fs, ms in latency.items()
        ]
        results["rows"] = rows
        write_json(run_dir / "results.json", results)
        write_json(out_dir / "results.json", results)
        video = copy_success_video(ev_dir, out_dir)
        inits = (
            f"0..{ev_cfg.init_states - 1}"
            if ev_cfg.init_indices is None
            else ", ".join(str(i) for i in ev_cfg.init_indices)
        )
        lines += [
            f"## Closed loop: {len(ev_cfg.jobs())} episodes per fs (init states "
            f"{inits} of the evaluation set, never a demo's), r="
            f"{ev_cfg.replan}, H={policy_cfg.H}",
            "",
            "Success (%), Wilson 95% half-width:",
            "",
            schedule_table(episodes),
            "",
        ]
        if len(ev_cfg.fs) > 1:
            fss = sorted(ev_cfg.fs)
            lines += [
                f"Paired fs={fss[0]} against fs={fss[-1]} (same init states and noise):",
                "",
                paired_table(episodes, fss[0], fss[-1]),
                "",
            ]
        lines += [
            "Per-query latency (batch 1, one thread, median): "
            + ", ".join(f"fs={fs}: {ms:.1f} ms" for fs, ms in latency.items())
            + (
                f" (ratio fs={max(latency)}/fs={min(latency)}: "
                f"{latency[max(latency)] / latency[min(latency)]:.2f}x)"
                if len(latency) > 1
                else ""
            ),
            "",
            f"Video of one success: {video}"
            if video
            else "No recorded episode succeeded "
            "(closed_loop.videos sets how many are recorded per task).",
            "",
            f"Per-episode rows and per-task rates: {ev_dir}/episodes.jsonl, {ev_dir}/summary.md. "
            f"Total wall time {time.time() - start:.0f} s.",
            "",
        ]
    if cached and cfg.closed_loop is None:  # a cache read: keep the summaries as written
        print("\n".join(lines))
        return
    atomic_write_text(run_dir / "summary.md", "\n".join(lines))
    atomic_write_text(out_dir / "summary.md", "\n".join(lines))
    print("\n".join(lines))


def copy_success_video(ev_dir: Path, out_dir: Path) -> Path | None:
    """Copies one recorded successful episode (fs=1 first) to ``out_dir/success.mp4``."""
    videos = sorted(
        (ev_dir / "videos").glob("*.mp4"), key=lambda p: ("_fs1." not in p.name, p.name)
    )
    done = {}
    if (ev_dir / "episodes.jsonl").exists():
        for line in (ev_dir / "episodes.jsonl").read_text().splitlines():
            r = json.loads(line)
            done[f"{r['suite']}_t{r['task']}_i{r['init_index']}_fs{r['fs']}.mp4"] = r["success"]
    for video in videos:
        if done.get(video.name):
            target = out_dir / "success.mp4"
            atomic_write_bytes(target, video.read_bytes())
            return target
    return None


if __name__ == "__main__":
    main()
