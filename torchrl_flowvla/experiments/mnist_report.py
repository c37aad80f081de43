"""The image-to-text MNIST study's figures and ``summary.md``, from its finished runs
(:mod:`torchrl_flowvla.experiments.mnist_image_to_text`)."""

from __future__ import annotations

import numpy as np

from torchrl_flowvla.components import schedule_spec
from torchrl_flowvla.io import atomic_write_text, save_figure

__all__ = ["plot_figures", "write_summary"]


def _exact(res, fs):
    return 100 * res["accuracy"][str(fs)]["exact_match"]


def plot_figures(cfg, runs, results, t_grid, out_dir):
    """The study's figures: the v-MSE profiles, and exact match against fs per run."""
    import matplotlib.pyplot as plt  # headless machines fall back to the Agg backend

    fss = [int(f) for f in cfg.eval.flow_steps]
    sched_runs = [r for r in runs if "schedule" in r["roles"]]
    # (a) profile
    fig, ax = plt.subplots(figsize=(5, 4))
    for r in sched_runs:
        ax.plot(t_grid, results[r["name"]]["v_mse"], marker="o", label=r["schedule"])
    ax.set_xlabel("flow time $t$ (0 = noise, 1 = data)")
    ax.set_ylabel("fixed-time v-MSE (test grids)")
    ax.set_yscale("log")
    ax.axvspan(0, 0.05, color="grey", alpha=0.15)
    ax.legend()
    ax.set_title("MNIST image-to-text: velocity-loss profile")
    fig.tight_layout()
    save_figure(fig, out_dir / "figure_profile.png", dpi=120)
    plt.close(fig)
    # (b) schedule bars
    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.arange(len(sched_runs))
    for i, fs in enumerate(fss):
        ax.bar(
            x + (i - (len(fss) - 1) / 2) * 0.8 / len(fss),
            [_exact(results[r["name"]], fs) for r in sched_runs],
            0.8 / len(fss),
            label=f"fs={fs}",
        )
    ax.set_xticks(x, [r["schedule"] for r in sched_runs])
    ax.set_ylabel("exact match (%) on test grids")
    ax.set_title("time-schedule ablation")
    ax.legend()
    fig.tight_layout()
    save_figure(fig, out_dir / "figure_schedules.png", dpi=120)
    plt.close(fig)
    # ablations: (a) encoder width, (b) decoder compensation
    spec = schedule_spec(cfg.ablation.schedule)
    width_runs = sorted(
        [r for r in runs if "encoder_width" in r["roles"]], key=lambda r: r["encoder_width"]
    )
    big = next(r for r in runs if "big_decoder" in r["roles"])
    weak = width_runs[0]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for fs in fss:
        axes[0].plot(
            [r["encoder_width"] for r in width_runs],
            [_exact(results[r["name"]], fs) for r in width_runs],
            marker="o",
            label=f"fs={fs}",
        )
    axes[0].set_xscale("log", base=2)
    axes[0].set_xlabel("CNN encoder base width")
    axes[0].set_ylabel("exact match (%)")
    axes[0].set_title(f"(a) encoder scale, {spec}")
    axes[0].legend()
    labels = [
        f"w={weak['encoder_width']}, L={weak['depth']}",
        f"w={big['encoder_width']}, L={big['depth']}",
        f"w={width_runs[-1]['encoder_width']}, L={width_runs[-1]['depth']}",
    ]
    xs = np.arange(3)
    for i, fs in enumerate(fss):
        vals = [_exact(results[r["name"]], fs) for r in (weak, big, width_runs[-1])]
        axes[1].bar(
            xs + (i - (len(fss) - 1) / 2) * 0.8 / len(fss), vals, 0.8 / len(fss), label=f"fs={fs}"
        )
    axes[1].set_xticks(xs, labels)
    axes[1].set_ylabel("exact match (%)")
    axes[1].set_title("(b) bigger decoder with the weakest encoder")
    axes[1].legend()
    fig.tight_layout()
    save_figure(fig, out_dir / "figure_ablations.png", dpi=120)
    plt.close(fig)


def write_summary(cfg, runs, results, t_grid, path, elapsed, preset):
    fss = [int(f) for f in cfg.eval.flow_steps]
    head = " | ".join(f"exact fs={fs} | token fs={fs}" for fs in fss)
    sep = "|---|" + "---|" * (2 * len(fss))

    def cells(res):
        return " | ".join(
            f"{100 * res['accuracy'][str(fs)]['exact_match']:.1f} | {100 * res['accuracy'][str(fs)]['token_accuracy']:.1f}"
            for fs in fss
        )

    def table(rows, label):
        out = [f"| {label} | {head} |", sep]
        out += [f"| {name} | {cells(results[r['name']])} |" for name, r in rows]
        return out

    m = cfg.model
    lines = [
        "# Image-to-text MNIST",
        "",
        f"Preset `{preset}`. {cfg.data.n_train} train / {cfg.data.n_test} test grids from disjoint "
        f"digit pools (test_fraction {cfg.data.test_fraction}); d_model {m.d_model}, {m.depth} layers, "
        f"{m.heads} heads, mlp {m.mlp_dim}; {cfg.train.epochs} epochs at batch {cfg.train.batch_size}, "
        f"lr {cfg.train.lr} (warmup {cfg.train.warmup_epochs} epochs + cosine), CE weight "
        f"{cfg.train.ce_weight}; seed {cfg.train.seed}. All numbers are on the held-out test grids, "
        "in %. Exact match: all 16 digits right.",
        "",
        "## Time schedules",
        "",
        *table([(r["schedule"], r) for r in runs if "schedule" in r["roles"]], "schedule"),
        "",
        "Pure noise trains only at t=0, so its fs>1 rows query the network off its training times.",
        "",
        f"## (a) CNN encoder scale ({schedule_spec(cfg.ablation.schedule)})",
        "",
        *table(
            [
                (f"width {r['encoder_width']}", r)
                for r in sorted(
                    [r for r in runs if "encoder_width" in r["roles"]],
                    key=lambda r: r["encoder_width"],
                )
            ],
            "encoder",
        ),
        "",
        "## (b) Decoder-scale compensation (weakest encoder)",
        "",
        *table(
            [
                (f"width {r['encoder_width']}, {r['depth']} layers, mlp {r['mlp_dim']}", r)
                for r in sorted(
                    [
                        r
                        for r in runs
                        if r["encoder_width"] == min(cfg.ablation.encoder_widths)
                        and r["schedule"] == schedule_spec(cfg.ablation.schedule)
                    ],
                    key=lambda r: r["depth"],
                )
            ],
            "model",
        ),
        "",
        "## Fixed-time v-MSE on the test grids (summed over the 20 x d target, mean over grids)",
        "",
        "| schedule | " + " | ".join(f"t={t:.2f}" for t in t_grid) + " |",
        "|---|" + "---|" * len(t_grid),
    ]
    for r in runs:
        if "schedule" in r["roles"]:
            lines.append(
                f"| {r['schedule']} | "
                + " | ".join(f"{v:.1f}" for v in results[r["name"]]["v_mse"])
                + " |"
            )
    lines += ["", f"Wall time: {elapsed:.0f} s.", ""]
    atomic_write_text(path, "\n".join(lines))
