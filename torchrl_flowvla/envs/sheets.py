"""Contact sheets: both cameras for one init state of every task, and one per probe.

``python -m torchrl_flowvla.contact_sheets out=sheets image_size=64`` writes
``tasks.png`` (4 suites x 10 tasks, agentview above wrist) and ``probe_<name>.png`` for
each perturbation (task 1 of each suite: unperturbed beside perturbed, both cameras,
with the instruction when the probe changes it), and ``probe_varied.png`` (the
distribution-shift set: six episodes of task 1 per suite, each with its factors). Frames are shown at their rendered
size, upscaled without smoothing, so what you see is what a 64x64 policy sees.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

from torchrl_flowvla.envs.suites import SUITES, TASKS_PER_SUITE
from torchrl_flowvla.envs.tabletop import TabletopEnv
from torchrl_flowvla.io import save_figure


def first_frames(
    suite: str,
    task: int,
    image_size: int,
    perturbation: str | None = None,
    init_state_index: int = 0,
):
    """(agentview HWC, wrist HWC, instruction) after reset to ``init_state_index``."""
    env = TabletopEnv(
        suite,
        task,
        image_size=image_size,
        perturbation=perturbation,
        init_state_mode="fixed",
        init_state_index=init_state_index,
    )
    td = env.reset()
    out = (
        td["observation", "image"].permute(1, 2, 0).numpy(),
        td["observation", "wrist_image"].permute(1, 2, 0).numpy(),
        str(td["language_instruction"]),
    )
    env.close()
    return out


def _blank(ax, text: str = "") -> None:
    ax.set_xticks([])
    ax.set_yticks([])
    if text:
        ax.text(0.5, 0.5, text, ha="center", va="center", fontsize=7, transform=ax.transAxes)


def task_sheet(out: Path, image_size: int = 64) -> Path:
    import matplotlib.pyplot as plt  # here, not at import: importing changes nothing

    fig, axes = plt.subplots(2 * len(SUITES), TASKS_PER_SUITE, figsize=(15, 13))
    for s, suite in enumerate(SUITES):
        for t in range(TASKS_PER_SUITE):
            agent, wrist, instruction = first_frames(suite, t, image_size)
            for r, img in enumerate((agent, wrist)):
                ax = axes[2 * s + r, t]
                ax.imshow(img, interpolation="nearest")
                _blank(ax)
            axes[2 * s, t].set_title(
                "\n".join(textwrap.wrap(f"{suite}/{t}: {instruction}", 26)), fontsize=5.5
            )
        axes[2 * s, 0].set_ylabel(f"{suite}\nagentview", fontsize=8)
        axes[2 * s + 1, 0].set_ylabel("wrist", fontsize=8)
    fig.suptitle(f"Tabletop suites, init state 0, {image_size}x{image_size}", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out / "tasks.png")


def probe_sheet(out: Path, perturbation: str, image_size: int = 64, task: int = 1) -> Path:
    import matplotlib.pyplot as plt  # here, not at import: importing changes nothing

    fig, axes = plt.subplots(len(SUITES), 4, figsize=(8.5, 10))
    titles = ("agentview", f"agentview: {perturbation}", "wrist", f"wrist: {perturbation}")
    for s, suite in enumerate(SUITES):
        base = first_frames(suite, task, image_size)
        try:
            new = first_frames(suite, task, image_size, perturbation)
        except ValueError as err:
            new = None
            reason = str(err).split(":")[0]
        frames = (
            base[0],
            None if new is None else new[0],
            base[1],
            None if new is None else new[1],
        )
        for c, img in enumerate(frames):
            ax = axes[s, c]
            if img is None:
                _blank(ax, "n/a\n" + "\n".join(textwrap.wrap(reason, 22)))
            else:
                ax.imshow(img, interpolation="nearest")
                _blank(ax)
            if s == 0:
                ax.set_title(titles[c], fontsize=8)
        label = f"{suite}/{task}\n" + "\n".join(textwrap.wrap(base[2], 30))
        if new is not None and new[2] != base[2]:
            label += "\n->\n" + "\n".join(textwrap.wrap(new[2], 30))
        axes[s, 0].set_ylabel(label, fontsize=6)
    fig.suptitle(f"probe: {perturbation} (left: unperturbed)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out / f"probe_{perturbation}.png")


def varied_sheet(out: Path, image_size: int = 64, task: int = 1, episodes: int = 6) -> Path:
    """The varied set: agentview at the first ``episodes`` init states of task ``task`` of
    each suite, each titled with its factors and strengths."""
    import matplotlib.pyplot as plt  # here, not at import: importing changes nothing

    from torchrl_flowvla.envs.perturbations import varied_factors
    from torchrl_flowvla.envs.suites import get_task

    fig, axes = plt.subplots(len(SUITES), episodes, figsize=(1.6 * episodes, 7.5))
    for s, suite in enumerate(SUITES):
        for i in range(episodes):
            img = first_frames(suite, task, image_size, "varied", init_state_index=i)[0]
            ax = axes[s, i]
            ax.imshow(img, interpolation="nearest")
            _blank(ax)
            factors = varied_factors(get_task(suite, task), i)
            ax.set_title(
                "\n".join(f"{k.replace('_', ' ')} {a:.2f}" for k, a in factors.items()), fontsize=5
            )
        axes[s, 0].set_ylabel(f"{suite}/{task}", fontsize=7)
    fig.suptitle("varied: a seeded mild combination per episode (init states 0..5)", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, out / "probe_varied.png")


if __name__ == "__main__":  # the command's old path: it lives in torchrl_flowvla.contact_sheets
    from torchrl_flowvla.contact_sheets import main

    main()
