"""8-mode ring toy: condition strength shapes the velocity-loss profile (paper Fig. 1).

For each condition (none / adjacent two-mode group / exact mode identity):
  1. the oracle R_v(t, c) on a t grid (closed form per x_t, Monte Carlo over x_t);
  2. the same uniform-time MLP flow trained over several seeds, and its fixed-time v-MSE
     on held-out samples;
  3. one-step against ten-step sample quality (conditional energy distance to held-out data).

Paper coordinate: t = 0 is noise, t = 1 is data. Toy targets are single 2-D points, so the
execution knobs r and H do not apply (written as null in results.json).

    python recipes/toy_ring/train.py preset=ci|cpu|paper out_dir=...
    python -m torchrl_flowvla.experiments.toy_ring preset=ci|cpu|paper out_dir=...   # the same
"""

from __future__ import annotations

import matplotlib.pyplot as plt  # headless machines fall back to the Agg backend
import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictModule

import torchrl_flowvla.experiments.flow_schemas  # noqa: F401  (registers the schema)
from torchrl_flowvla.components import (
    EulerSampler,
    FlowMatchingLoss,
    MLPVelocityHead,
    check_flow_steps,
    gaussian_mixture_velocity_loss,
    schedule_spec,
    velocity_profile,
)
from torchrl_flowvla.components.keys import CONDITION, FLOW_TIME, NOISE, SAMPLE, VELOCITY
from torchrl_flowvla.data.toy import RING_CONDITIONS, RingToy
from torchrl_flowvla.evaluation.statistics import (
    conditional_energy_distance,
    mean_std,
    mode_hit_rate,
    profile_follows,
)
from torchrl_flowvla.experiments.recipe import Run, recipe_main
from torchrl_flowvla.io import (
    atomic_write_text,
    result_row,
    save_figure,
)
from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.sources import RandomBatches
from torchrl_flowvla.training.trainer import Trainer

CONDITION_TITLES = {
    "none": "no condition",
    "group": "adjacent two-mode group",
    "mode": "exact mode identity",
}


def validate(cfg: DictConfig) -> None:
    """Fails before any work on a bad config value, naming it."""
    for c in cfg.conditions:
        if c not in RING_CONDITIONS:
            raise ValueError(f"conditions: unknown condition {c!r}; known: {list(RING_CONDITIONS)}")
    schedule_spec(cfg.schedule)
    for fs in cfg.eval.flow_steps:
        check_flow_steps(fs)
    RingToy("none", n_modes=cfg.toy.n_modes, radius=cfg.toy.radius, std=cfg.toy.std)
    for name in ("steps", "batch_size", "n_train"):
        if int(cfg.train[name]) < 1:
            raise ValueError(f"train.{name} must be >= 1, got {cfg.train[name]!r}")
    if not cfg.train.seeds:
        raise ValueError("train.seeds must list at least one seed")
    if int(cfg.eval.t_points) < 2:
        raise ValueError(f"eval.t_points must be >= 2, got {cfg.eval.t_points!r}")
    trainer_config(cfg, seed=0)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={cfg.device!r} but CUDA is not available")


def trainer_config(cfg: DictConfig, seed: int) -> TrainerConfig:
    """The Trainer's config from ``cfg.train`` (no warmup; bf16 with ``train.amp=bf16``)."""
    return TrainerConfig.from_section(
        cfg.train,
        steps=int(cfg.train.steps),
        warmup_steps=0,
        seed=seed,
    )


def make_flow(cfg: DictConfig, n_conditions: int, device: torch.device):
    """Condition encoder (embedding -> "condition") and velocity network (MLP head)."""
    encoder = TensorDictModule(
        torch.nn.Embedding(n_conditions, cfg.model.condition_dim),
        in_keys=["condition_id"],
        out_keys=[CONDITION],
    ).to(device)
    head = MLPVelocityHead(
        (2,),
        condition_dim=cfg.model.condition_dim,
        hidden_dim=cfg.model.hidden_dim,
        depth=cfg.model.depth,
        time_dim=cfg.model.time_dim,
    ).to(device)
    velocity = TensorDictModule(head, in_keys=[SAMPLE, FLOW_TIME, CONDITION], out_keys=[VELOCITY])
    return encoder, velocity


def train_one(cfg, toy: RingToy, seed: int, device, logger, train_data):
    torch.manual_seed(seed)
    gen = torch.Generator(device=device).manual_seed(seed)
    encoder, velocity = make_flow(cfg, toy.n_conditions, device)
    loss_module = FlowMatchingLoss(velocity, cfg.schedule, condition_encoder=encoder, generator=gen)
    trainer = Trainer(
        loss_module,
        loss_module.parameters(),
        RandomBatches(train_data, int(cfg.train.batch_size), seed=10_000 + seed, device=device),
        trainer_config(cfg, seed=seed),
        logger=logger,
        device=device,
        prefetch=False,
        progress=True,
    )
    trainer.fit()
    return loss_module, encoder, velocity


@torch.no_grad()
def sample_quality(cfg, toy, encoder, velocity, heldout, seed, device) -> dict[int, tuple]:
    """Conditional energy distance and mode hit rate of fs-step samples (one shared noise draw)."""
    gen = torch.Generator().manual_seed(20_000 + seed)
    cond = heldout["condition_id"]
    x0 = torch.randn(cond.shape[0], 2, generator=gen)
    out = {}
    for fs in cfg.eval.flow_steps:
        sampler = EulerSampler(velocity, (2,), condition_encoder=encoder, fs=fs)
        td = heldout.select("condition_id").to(device)
        td.set(NOISE, x0.to(device))
        x = sampler(td)["action"].float().cpu()
        ed = conditional_energy_distance(x, cond, heldout["action"], cond)
        out[int(fs)] = (ed, mode_hit_rate(x, cond, toy.means, toy.std, toy.weights), x)
    return out


def plot_figure(cfg, toys, heldouts, t_grid, oracle, learned, path):
    conds = list(cfg.conditions)
    fig, axes = plt.subplots(2, len(conds), figsize=(4.2 * len(conds), 8), squeeze=False)
    for j, c in enumerate(conds):
        ax = axes[0, j]
        x, cid = heldouts[c]["action"], heldouts[c]["condition_id"]
        ax.scatter(x[:, 0], x[:, 1], c=cid, cmap="tab10", s=3, alpha=0.6, vmin=0, vmax=9)
        ax.set_title(f"{CONDITION_TITLES[c]} ({toys[c].n_conditions} value(s))")
        ax.set_aspect("equal")
        ax.set_xlabel("$x_1[0]$")
        ax.set_ylabel("$x_1[1]$")
        ax = axes[1, j]
        stack = torch.stack(learned[c])  # [S, T]
        mean, std = (
            stack.mean(0),
            stack.std(0) if stack.shape[0] > 1 else torch.zeros_like(stack[0]),
        )
        ax.plot(t_grid, oracle[c], "k--", lw=2, label="oracle $R_v(t,c)$")
        ax.plot(t_grid, mean, color="C0", lw=2, label=f"learned v-MSE ({stack.shape[0]} seeds)")
        ax.fill_between(t_grid, (mean - std).clamp_min(1e-6), mean + std, color="C0", alpha=0.3)
        ax.set_yscale("log")
        ax.set_xlabel("flow time $t$ (0 = noise, 1 = data)")
        ax.set_ylabel("velocity loss")
        ax.axvspan(0, 0.05, color="grey", alpha=0.15)
        ax.legend(fontsize=8)
    fig.suptitle(f"8-mode ring, schedule {schedule_spec(cfg.schedule)}")
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)


def plot_samples(cfg, samples, heldouts, path):
    conds, fss = list(cfg.conditions), [int(f) for f in cfg.eval.flow_steps]
    fig, axes = plt.subplots(
        len(fss), len(conds), figsize=(4 * len(conds), 4 * len(fss)), squeeze=False
    )
    for j, c in enumerate(conds):
        for i, fs in enumerate(fss):
            ax = axes[i, j]
            x = samples[c][fs]
            ax.scatter(
                x[:, 0],
                x[:, 1],
                c=heldouts[c]["condition_id"],
                cmap="tab10",
                s=3,
                alpha=0.6,
                vmin=0,
                vmax=9,
            )
            ax.set_title(f"{CONDITION_TITLES[c]}, fs={fs} (seed {cfg.train.seeds[0]})")
            lim = cfg.toy.radius + 4 * cfg.toy.std
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_aspect("equal")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    plt.close(fig)


def write_summary(cfg, rows_by_cond, path, elapsed, preset):
    sched = schedule_spec(cfg.schedule)
    seeds = list(cfg.train.seeds)
    lines = [
        "# 8-mode ring toy: oracle vs learned velocity-loss profiles",
        "",
        f"Preset `{preset}`; schedule `{sched}`; seeds {seeds}; "
        f"{cfg.train.steps} steps at batch {cfg.train.batch_size} on {cfg.train.n_train} training "
        f"samples; {cfg.eval.n_heldout} held-out samples; oracle Monte Carlo n_mc={cfg.eval.n_mc} "
        f"draws of x_t per condition value and t; t grid of {cfg.eval.t_points} points.",
        f"Ring: {cfg.toy.n_modes} modes at radius {cfg.toy.radius}, per-mode std {cfg.toy.std}. "
        "Paper coordinate: t=0 is noise, t=1 is data. Learned values are mean ± std over seeds.",
        "",
        "## Velocity-loss endpoints",
        "",
        "| condition | oracle R_v(0) | learned v-MSE(0) | oracle R_v(1) | learned v-MSE(1) "
        "| corr(log) | median rel. excess | follows oracle |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c, r in rows_by_cond.items():
        lines.append(
            f"| {c} | {r['oracle0']:.3f} | {r['learned0'][0]:.3f} ± {r['learned0'][1]:.3f} "
            f"| {r['oracle1']:.3f} | {r['learned1'][0]:.3f} ± {r['learned1'][1]:.3f} "
            f"| {r['corr']:.3f} | {r['gap']:+.3f} | {'yes' if r['follows'] else 'no'} |"
        )
    lines += [
        "",
        f"'Follows' means corr(log learned, log oracle) over the t grid >= {cfg.eval.follow_corr} "
        f"and median (learned - oracle)/oracle <= {cfg.eval.follow_rel_gap}.",
        "",
        "## One-step against multi-step decoding",
        "",
        "Conditional energy distance (Euclidean, U-statistic) between Euler samples and held-out "
        "targets, averaged over condition values by p(c); lower is better. 'floor' is the same "
        "statistic between two independent draws of the true conditional target.",
        "",
        "| condition | " + " | ".join(f"fs={fs}" for fs in cfg.eval.flow_steps) + " | floor |",
        "|---|" + "---|" * (len(cfg.eval.flow_steps) + 1),
    ]
    for c, r in rows_by_cond.items():
        cells = [
            f"{r['ed'][int(fs)][0]:.4f} ± {r['ed'][int(fs)][1]:.4f}" for fs in cfg.eval.flow_steps
        ]
        lines.append(f"| {c} | " + " | ".join(cells) + f" | {r['floor']:.4f} |")
    lines += [
        "",
        "Mode hit rate: share of samples within 3 std of a mode that their condition allows "
        "(one-step decoding lands on E[x1 | c], so it hits only when the condition resolves the mode).",
        "",
        "| condition | " + " | ".join(f"fs={fs}" for fs in cfg.eval.flow_steps) + " |",
        "|---|" + "---|" * len(cfg.eval.flow_steps),
    ]
    for c, r in rows_by_cond.items():
        cells = [
            f"{r['hit'][int(fs)][0]:.3f} ± {r['hit'][int(fs)][1]:.3f}" for fs in cfg.eval.flow_steps
        ]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines += ["", f"Wall time: {elapsed:.0f} s.", ""]
    atomic_write_text(path, "\n".join(lines))


@recipe_main("toy_ring", validate)
def main(cfg: DictConfig, run: Run) -> None:
    device, out_dir, logger = run.device, run.out_dir, run.logger
    t_grid = torch.linspace(0, 1, int(cfg.eval.t_points))
    schedule = schedule_spec(cfg.schedule)
    rows, summary_rows = [], {}
    toys, heldouts, oracles, learned, samples = {}, {}, {}, {}, {}

    for c in cfg.conditions:
        c_idx = RING_CONDITIONS.index(c)  # seeds depend on the condition, not on its position
        toy = RingToy(c, n_modes=cfg.toy.n_modes, radius=cfg.toy.radius, std=cfg.toy.std)
        toys[c] = toy
        # Data: a fixed training set and an independent held-out set (different seeds).
        train_data = toy.sample(
            cfg.train.n_train, generator=torch.Generator().manual_seed(1_000 + c_idx)
        )
        heldout = toy.sample(
            cfg.eval.n_heldout, generator=torch.Generator().manual_seed(2_000 + c_idx)
        )
        heldouts[c] = heldout
        # 1. Oracle.
        oracle = gaussian_mixture_velocity_loss(
            t_grid,
            toy.means,
            toy.std,
            toy.weights,
            condition_probs=toy.condition_probs,
            n_mc=cfg.eval.n_mc,
            generator=torch.Generator().manual_seed(3_000 + c_idx),
        ).float()
        oracles[c] = oracle
        rows.append(
            result_row(
                "toy_ring",
                "oracle_R_v",
                oracle.tolist(),
                condition=c,
                n_mc=int(cfg.eval.n_mc),
                t=t_grid.tolist(),
            )
        )
        floor = conditional_energy_distance(
            toy.sample_given(
                heldout["condition_id"], generator=torch.Generator().manual_seed(4_000 + c_idx)
            ),
            heldout["condition_id"],
            heldout["action"],
            heldout["condition_id"],
        )
        # 2-3. Learned flows.
        learned[c], eds = [], {int(fs): [] for fs in cfg.eval.flow_steps}
        hits = {int(fs): [] for fs in cfg.eval.flow_steps}
        for seed in cfg.train.seeds:
            loss_module, encoder, velocity = train_one(
                cfg, toy, int(seed), device, logger, train_data
            )
            prof = velocity_profile(
                loss_module,
                heldout.to(device),
                t_grid,
                generator=torch.Generator().manual_seed(5_000 + int(seed)),
            )["v_mse"].cpu()
            learned[c].append(prof)
            rows.append(
                result_row(
                    "toy_ring",
                    "v_mse",
                    prof.tolist(),
                    condition=c,
                    schedule=schedule,
                    seed=int(seed),
                    t=t_grid.tolist(),
                )
            )
            quality = sample_quality(cfg, toy, encoder, velocity, heldout, int(seed), device)
            for fs, (ed, hit, x) in quality.items():
                eds[fs].append(ed)
                hits[fs].append(hit)
                for metric, value in (("conditional_energy_distance", ed), ("mode_hit_rate", hit)):
                    rows.append(
                        result_row(
                            "toy_ring",
                            metric,
                            value,
                            condition=c,
                            schedule=schedule,
                            seed=int(seed),
                            fs=fs,
                        )
                    )
                if seed == cfg.train.seeds[0]:
                    samples.setdefault(c, {})[fs] = x
        stack = torch.stack(learned[c])
        follows, corr, gap = profile_follows(
            stack.mean(0),
            oracle,
            min_corr=cfg.eval.follow_corr,
            max_rel_gap=cfg.eval.follow_rel_gap,
        )
        summary_rows[c] = {
            "oracle0": float(oracle[0]),
            "oracle1": float(oracle[-1]),
            "learned0": mean_std(stack[:, 0].tolist()),
            "learned1": mean_std(stack[:, -1].tolist()),
            "corr": corr,
            "gap": gap,
            "follows": follows,
            "floor": floor,
            "ed": {fs: mean_std(v) for fs, v in eds.items()},
            "hit": {fs: mean_std(v) for fs, v in hits.items()},
        }
        rows.append(result_row("toy_ring", "energy_distance_floor", floor, condition=c))

    elapsed = run.elapsed
    run.write_results(rows)
    write_summary(cfg, summary_rows, out_dir / "summary.md", elapsed, run.preset)
    plot_figure(cfg, toys, heldouts, t_grid, oracles, learned, out_dir / "figure_profiles.png")
    plot_samples(cfg, samples, heldouts, out_dir / "figure_samples.png")
    print(
        f"wrote {out_dir}/results.json, summary.md, figure_profiles.png, figure_samples.png "
        f"in {elapsed:.0f} s"
    )


if __name__ == "__main__":
    main()
