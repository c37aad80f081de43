"""The decoder diagnostic: what the Euler sampler returns on held-out observations, per
number of steps ``fs`` and decoding temperature ``noise_scale``, against the expert's chunk.

For each held-out observation the policy decodes ``draws`` chunks from paired noise (the same
``x0`` draws at every ``fs`` and scale, each multiplied by the scale), and the diagnostic
reports, in the action's own units, summed over its dimensions and averaged over the
unpadded chunk steps:

- ``spread``: the variance over draws (how wide the decoded distribution is);
- ``draw_error``: the squared error of one draw to the expert's chunk (what closed loop
  executes);
- ``mean_error``: the squared error of the mean of the draws (the distribution's centre);
- ``jitter``: the squared second difference along the chunk (a smooth offset has none),
  beside ``expert_jitter``, the same of the expert's chunks.

``draw_error = mean_error + spread`` up to the draws' finite count: a decoder whose draws are
wide but centred loses to its own mean. ``spread_per_dim`` splits the spread by action
dimension (the gripper's is the last). The velocity-loss profile
(:func:`~torchrl_flowvla.components.velocity_profile`) is the training-side view of the same
policy; this is the sampling side.

    python -m torchrl_flowvla.diagnose_decoder checkpoint=RUN/policy.pt data=DEMOS
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from torchrl_flowvla.components.keys import NOISE
from torchrl_flowvla.components.samplers import check_flow_steps, check_noise_scale
from torchrl_flowvla.policies.flow_vla import FlowVLAPolicy

__all__ = ["CHUNK", "check_diagnostic_options", "decoder_diagnostic", "plot_decoder_diagnostic"]

CHUNK = ("vla_action", "chunk")


def check_diagnostic_options(fs, noise_scales, draws) -> tuple[list[int], list[float], int]:
    fs = [check_flow_steps(f) for f in ([fs] if isinstance(fs, int) else fs)]
    scales = [check_noise_scale(s) for s in noise_scales]
    if not fs or not scales:
        raise ValueError(f"fs and noise_scales must be non-empty, got {fs} and {scales}")
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 2:
        raise ValueError(f"draws must be an integer >= 2 (a spread needs two), got {draws!r}")
    return fs, scales, draws


def _second_difference_sq(chunks: torch.Tensor, valid: torch.Tensor) -> tuple[float, int]:
    """Sum over dims of the squared second difference along H, averaged where all three
    steps are unpadded. ``chunks`` ``[..., N, H, A]``, ``valid`` ``[N, H]``."""
    d2 = chunks[..., 2:, :] - 2 * chunks[..., 1:-1, :] + chunks[..., :-2, :]
    ok = valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2]  # [N, H - 2]
    per = d2.pow(2).sum(-1)  # [..., N, H - 2]
    n = int(ok.sum()) * (per.numel() // ok.numel())
    return float((per * ok).sum() / max(n, 1)), n


@torch.no_grad()
def decoder_diagnostic(
    policy: FlowVLAPolicy,
    heldout: TensorDictBase,
    *,
    fs: Sequence[int] = (1, 2, 3, 5, 10),
    noise_scales: Sequence[float] = (0.0, 0.5, 1.0),
    draws: int = 16,
    seed: int = 0,
    batch_size: int = 256,
) -> list[dict]:
    """One row per ``(fs, noise_scale)``: the module docstring's statistics over
    ``heldout`` (a ``[N]`` tensordict with the policy's observation keys,
    ``("vla_action", "chunk")`` ``[N, H, action_dim]`` and ``action_is_pad`` ``[N, H]``, as
    :class:`~torchrl_flowvla.data.chunk_loader.ChunkLoader` samples them). The ``draws``
    noise tensors come from one generator seeded with ``seed``, shared by every cell."""
    fs, scales, draws = check_diagnostic_options(fs, noise_scales, draws)
    cfg = policy.config
    n = heldout.shape[0]
    if heldout.batch_dims != 1 or n < 1:
        raise ValueError(f"heldout must be a non-empty [N] tensordict, got {heldout.batch_size}")
    expert = heldout.get(CHUNK).float()
    if expert.shape[1:] != (cfg.H, cfg.action_dim):
        raise ValueError(
            f"heldout chunks are {tuple(expert.shape[1:])}; the policy decodes "
            f"(H, action_dim) = ({cfg.H}, {cfg.action_dim})"
        )
    pad = heldout.get("action_is_pad", None)
    valid = torch.ones(n, cfg.H, dtype=torch.bool) if pad is None else ~pad.bool()
    g = torch.Generator().manual_seed(int(seed))
    x0 = torch.randn(draws, n, cfg.H, cfg.model_action_dim, generator=g)
    obs = heldout.select(*policy.encoder.in_keys, strict=False)
    expert_jitter, _ = _second_difference_sq(expert, valid)
    steps = valid.sum().clamp_min(1)
    rows = []
    for f in fs:
        for s in scales:
            chunks = torch.empty(draws, n, cfg.H, cfg.action_dim)
            for k in range(draws if s > 0 else 1):  # at s = 0 every draw is the same
                for lo in range(0, n, batch_size):
                    part = obs[lo : lo + batch_size].clone()
                    part.set(NOISE, x0[k, lo : lo + batch_size])
                    out = policy(part, fs=f, noise_scale=s)
                    chunks[k, lo : lo + batch_size] = out.get(CHUNK).float().cpu()
            if s == 0:
                chunks[1:] = chunks[0]
            mask = valid[None, ..., None].float()  # [1, N, H, 1]
            mean = chunks.mean(0)
            var = chunks.var(0, unbiased=False)  # [N, H, A]
            per_dim = (var * valid[..., None]).sum((0, 1)) / steps
            draw_err = ((chunks - expert) ** 2 * mask).sum() / (draws * steps)
            mean_err = ((mean - expert) ** 2 * valid[..., None]).sum() / steps
            jitter, _ = _second_difference_sq(chunks, valid)
            rows.append(
                {
                    "fs": f,
                    "noise_scale": s,
                    "draws": draws,
                    "n": n,
                    "spread": float(per_dim.sum()),
                    "spread_per_dim": [float(v) for v in per_dim],
                    "draw_error": float(draw_err),
                    "mean_error": float(mean_err),
                    "jitter": jitter,
                    "expert_jitter": expert_jitter,
                }
            )
    return rows


def plot_decoder_diagnostic(rows: Sequence[dict], path, title: str = "") -> None:
    """Spread, draw error, mean error and jitter against fs, one line per noise scale."""
    import matplotlib.pyplot as plt

    from torchrl_flowvla.io import save_figure

    panels = [
        ("spread", "spread over draws"),
        ("draw_error", "error of a draw"),
        ("mean_error", "error of the mean of the draws"),
        ("jitter", "within-chunk jitter"),
    ]
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.2))
    for ax, (key, label) in zip(axes, panels, strict=True):
        for s in sorted({r["noise_scale"] for r in rows}):
            ps = sorted((r for r in rows if r["noise_scale"] == s), key=lambda r: r["fs"])
            ax.plot([r["fs"] for r in ps], [r[key] for r in ps], marker="o", label=f"scale {s:g}")
        if key == "jitter":
            ax.axhline(rows[0]["expert_jitter"], color="k", ls="--", lw=1, label="expert")
        ax.set_xscale("log")
        ax.set_xticks(sorted({r["fs"] for r in rows}))
        ax.set_xticklabels([str(f) for f in sorted({r["fs"] for r in rows})])
        ax.set_xlabel("fs (Euler steps)")
        ax.set_title(label, fontsize=9)
    axes[0].set_ylabel("squared action units, summed over dims")
    axes[-1].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)
