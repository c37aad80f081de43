"""Class-to-image: the sparse-condition contrast to image-to-text (paper Section 4).

A class label conditions a broad target (a whole image). The same flow components are trained
with a uniform schedule and with pure noise (t = 0 only). Reported on held-out data:
  - the fixed-time v-MSE profile (the paper reports a U shape for class-to-image);
  - sample quality at fs=1 and fs=10: the accuracy of a small classifier trained here on real
    images, and per-class diversity (mean pairwise L2 distance of samples, relative to real
    held-out images of the same class);
  - a grid of samples.

Paper coordinate: t = 0 is noise, t = 1 is data. r and H do not apply (null in results.json).

    python recipes/class_to_image/train.py preset=ci|cpu|paper out_dir=... [cifar_dir=...]
    python -m torchrl_flowvla.experiments.class_to_image preset=ci|cpu|paper out_dir=... [cifar_dir=...]   # the same
"""

from __future__ import annotations

import matplotlib.pyplot as plt  # headless machines fall back to the Agg backend
import torch
from omegaconf import DictConfig
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from tqdm import tqdm

import torchrl_flowvla.experiments.flow_schemas  # noqa: F401  (registers the schema)
from torchrl_flowvla.components import (
    EulerSampler,
    FlowMatchingLoss,
    MLPVelocityHead,
    check_flow_steps,
    schedule_spec,
    velocity_profile,
)
from torchrl_flowvla.components.keys import CONDITION, FLOW_TIME, NOISE, SAMPLE, VELOCITY
from torchrl_flowvla.data.mnist import load_cifar10, load_mnist, split_digit_pool
from torchrl_flowvla.evaluation.statistics import mean_pairwise_distance
from torchrl_flowvla.experiments.recipe import Run, recipe_main
from torchrl_flowvla.io import (
    atomic_write_text,
    result_row,
    save_figure,
)
from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.sources import RandomBatches
from torchrl_flowvla.training.trainer import Trainer


def validate(cfg: DictConfig) -> None:
    """Fails before any work on a bad config value, naming it."""
    for s in cfg.schedules:
        schedule_spec(s)
    for fs in cfg.eval.flow_steps:
        check_flow_steps(fs)
    for section, key in (
        ("train", "steps"),
        ("train", "batch_size"),
        ("classifier", "steps"),
        ("eval", "samples_per_class"),
    ):
        if int(cfg[section][key]) < 1:
            raise ValueError(f"{section}.{key} must be >= 1, got {cfg[section][key]!r}")
    if int(cfg.eval.samples_per_class) < 2:
        raise ValueError(
            f"eval.samples_per_class must be >= 2 (diversity), got {cfg.eval.samples_per_class}"
        )
    trainer_config(cfg, seed=0)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={cfg.device!r} but CUDA is not available")


def trainer_config(cfg, *, seed: int) -> TrainerConfig:
    """The Trainer's config from ``cfg.train`` (bf16 with ``train.amp=bf16``)."""
    return TrainerConfig.from_section(cfg.train, seed=seed)


def make_data(cfg):
    """Train / held-out TensorDicts with ``action`` (image in [-1, 1]) and ``condition_id``."""
    if cfg.data.cifar_dir:
        x_tr, y_tr = load_cifar10(cfg.data.cifar_dir, "train")
        x_te, y_te = load_cifar10(cfg.data.cifar_dir, "test")
        name = "cifar10"
    else:
        images, labels = load_mnist(cfg.data.data_dir)
        gen = torch.Generator().manual_seed(int(cfg.data.seed))
        tr, te = split_digit_pool(len(labels), cfg.data.test_fraction, generator=gen)
        x_tr, y_tr, x_te, y_te = images[tr, None], labels[tr], images[te, None], labels[te]
        name = "mnist"

    def td(x, y):
        return TensorDict(
            {"action": x.float() / 127.5 - 1.0, "condition_id": y}, batch_size=[len(y)]
        )

    return td(x_tr, y_tr), td(x_te, y_te), name


class SmallClassifier(nn.Module):
    """Two conv blocks and a linear layer: ``[B, C, S, S]`` in [-1, 1] -> 10 logits."""

    def __init__(self, channels: int, size: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, 32, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2),
            nn.Conv2d(32, 64, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2),
            nn.Flatten(),
            nn.Linear(64 * (size // 4) ** 2, 128),
            nn.ReLU(),
            nn.Linear(128, 10),
        )

    def forward(self, x):
        return self.net(x)


def train_classifier(cfg, train, test, device):
    torch.manual_seed(int(cfg.train.seed) + 100)
    x = train["action"]
    clf = SmallClassifier(x.shape[1], x.shape[-1]).to(device)
    opt = torch.optim.Adam(clf.parameters(), lr=cfg.classifier.lr)
    gen = torch.Generator().manual_seed(int(cfg.train.seed) + 101)
    for _ in tqdm(range(int(cfg.classifier.steps)), desc="classifier", mininterval=5.0):
        idx = torch.randint(len(train), (int(cfg.classifier.batch_size),), generator=gen)
        b = train[idx].to(device)
        loss = nn.functional.cross_entropy(clf(b["action"]), b["condition_id"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    clf.eval()
    with torch.no_grad():
        acc = (
            (clf(test["action"].to(device)).argmax(-1).cpu() == test["condition_id"]).float().mean()
        )
    return clf, float(acc)


def train_flow(cfg, schedule, train, device, logger):
    seed = int(cfg.train.seed)
    torch.manual_seed(seed)
    gen = torch.Generator(device=device).manual_seed(seed)
    event = tuple(train["action"].shape[1:])
    encoder = TensorDictModule(
        nn.Embedding(10, cfg.model.condition_dim), in_keys=["condition_id"], out_keys=[CONDITION]
    ).to(device)
    head = MLPVelocityHead(
        event,
        condition_dim=cfg.model.condition_dim,
        hidden_dim=cfg.model.hidden_dim,
        depth=cfg.model.depth,
        time_dim=cfg.model.time_dim,
    ).to(device)
    velocity = TensorDictModule(head, in_keys=[SAMPLE, FLOW_TIME, CONDITION], out_keys=[VELOCITY])
    loss_module = FlowMatchingLoss(velocity, schedule, condition_encoder=encoder, generator=gen)
    trainer = Trainer(
        loss_module,
        loss_module.parameters(),
        RandomBatches(train, int(cfg.train.batch_size), seed=seed + 1, device=device),
        trainer_config(cfg, seed=seed),
        logger=logger,
        device=device,
        prefetch=False,
    )
    trainer.fit()
    return loss_module, encoder, velocity


@torch.no_grad()
def sample_quality(cfg, encoder, velocity, clf, test, device):
    """Per fs: classifier accuracy w.r.t. the conditioning class, and relative diversity."""
    n = int(cfg.eval.samples_per_class)
    labels = torch.arange(10).repeat_interleave(n)
    event = tuple(test["action"].shape[1:])
    x0 = torch.randn(len(labels), *event, generator=torch.Generator().manual_seed(999))
    real_div = {
        c: mean_pairwise_distance(test["action"][test["condition_id"] == c]) for c in range(10)
    }
    out = {}
    for fs in cfg.eval.flow_steps:
        sampler = EulerSampler(velocity, event, condition_encoder=encoder, fs=int(fs))
        td = TensorDict({"condition_id": labels, NOISE: x0}, [len(labels)]).to(device)
        x = sampler(td)["action"].float().clamp(-1, 1).cpu()
        acc = float((clf(x.to(device)).argmax(-1).cpu() == labels).float().mean())
        div = sum(mean_pairwise_distance(x[labels == c]) / real_div[c] for c in range(10)) / 10
        out[int(fs)] = {"classifier_accuracy": acc, "relative_diversity": div, "samples": x}
    return out


def plot(cfg, t_grid, profiles, quality, out_dir, dataset):
    scheds = list(profiles)
    fig, ax = plt.subplots(figsize=(5, 4))
    for s in scheds:
        ax.plot(t_grid, profiles[s], marker="o", label=s)
    ax.set_xlabel("flow time $t$ (0 = noise, 1 = data)")
    ax.set_ylabel("fixed-time v-MSE (held-out images)")
    ax.set_yscale("log")
    ax.axvspan(0, 0.05, color="grey", alpha=0.15)
    ax.set_title(f"class-to-image ({dataset}): velocity-loss profile")
    ax.legend()
    fig.tight_layout()
    save_figure(fig, out_dir / "figure_profile.png", dpi=120)
    plt.close(fig)
    fss = [int(f) for f in cfg.eval.flow_steps]
    per = min(8, int(cfg.eval.samples_per_class))
    n = int(cfg.eval.samples_per_class)
    fig, axes = plt.subplots(
        len(scheds), len(fss), figsize=(3.2 * len(fss), 3.4 * len(scheds)), squeeze=False
    )
    for i, s in enumerate(scheds):
        for j, fs in enumerate(fss):
            x = quality[s][fs]["samples"]
            pick = torch.cat([x[c * n : c * n + per] for c in range(10)])  # [10 * per, C, H, W]
            c, h, w = pick.shape[1:]
            grid = pick.reshape(10, per, c, h, w).permute(0, 3, 1, 4, 2).reshape(10 * h, per * w, c)
            img = ((grid + 1) / 2).clamp(0, 1).numpy()
            axes[i, j].imshow(img.squeeze(-1) if c == 1 else img, cmap="gray" if c == 1 else None)
            axes[i, j].set_title(f"{s}, fs={fs}")
            axes[i, j].axis("off")
    fig.tight_layout()
    save_figure(fig, out_dir / "figure_samples.png", dpi=110)
    plt.close(fig)


@recipe_main("class_to_image", validate)
def main(cfg: DictConfig, run: Run) -> None:
    device, out_dir, logger = run.device, run.out_dir, run.logger
    train, test, dataset = make_data(cfg)
    clf, clf_acc = train_classifier(cfg, train, test, device)
    t_grid = torch.linspace(0, 1, int(cfg.eval.t_points))
    rows = [result_row("class_to_image", "classifier_test_accuracy", clf_acc, dataset=dataset)]
    profiles, quality = {}, {}
    for schedule in cfg.schedules:
        spec = schedule_spec(schedule)
        loss_module, encoder, velocity = train_flow(cfg, schedule, train, device, logger)
        prof = velocity_profile(
            loss_module, test.to(device), t_grid, generator=torch.Generator().manual_seed(7)
        )
        profiles[spec] = prof["v_mse"].tolist()
        quality[spec] = sample_quality(cfg, encoder, velocity, clf, test, device)
        fields = dict(schedule=spec, seed=int(cfg.train.seed), dataset=dataset)
        rows.append(
            result_row("class_to_image", "v_mse", profiles[spec], t=t_grid.tolist(), **fields)
        )
        for fs, q in quality[spec].items():
            for metric in ("classifier_accuracy", "relative_diversity"):
                rows.append(result_row("class_to_image", metric, q[metric], fs=fs, **fields))
    elapsed = run.elapsed
    run.write_results(rows, dataset=dataset)
    fss = [int(f) for f in cfg.eval.flow_steps]
    lines = [
        f"# Class-to-image ({dataset})",
        "",
        f"Preset `{run.preset}`; {len(train)} training / {len(test)} held-out images; MLP head "
        f"{cfg.model.depth}x{cfg.model.hidden_dim}; {cfg.train.steps} steps at batch {cfg.train.batch_size}; "
        f"seed {cfg.train.seed}. The judge classifier scores {100 * clf_acc:.1f}% on the held-out real images. "
        f"{cfg.eval.samples_per_class} samples per class, one shared noise draw across fs.",
        "",
        "| schedule | " + " | ".join(f"class acc fs={fs} | diversity fs={fs}" for fs in fss) + " |",
        "|---|" + "---|" * (2 * len(fss)),
    ]
    for s, q in quality.items():
        cells = " | ".join(
            f"{100 * q[fs]['classifier_accuracy']:.1f} | {q[fs]['relative_diversity']:.2f}"
            for fs in fss
        )
        lines.append(f"| {s} | {cells} |")
    argmins = {s: t_grid[int(torch.tensor(p).argmin())].item() for s, p in profiles.items()}
    lines += [
        "",
        "Diversity: mean pairwise L2 distance between samples of a class over the same for real "
        "held-out images of that class (1 = as diverse as the data, 0 = collapsed), averaged over classes.",
        "",
        "## Fixed-time v-MSE on held-out images (summed over pixels, mean over images)",
        "",
        "| schedule | " + " | ".join(f"t={t:.2f}" for t in t_grid.tolist()) + " | argmin t |",
        "|---|" + "---|" * (len(t_grid) + 1),
    ]
    for s, p in profiles.items():
        lines.append(f"| {s} | " + " | ".join(f"{v:.1f}" for v in p) + f" | {argmins[s]:.2f} |")
    lines += ["", f"Wall time: {elapsed:.0f} s.", ""]
    atomic_write_text(out_dir / "summary.md", "\n".join(lines))
    plot(cfg, t_grid.tolist(), profiles, quality, out_dir, dataset)
    print(f"wrote {out_dir}/results.json, summary.md and figures in {elapsed:.0f} s")


if __name__ == "__main__":
    main()
