"""Image-to-text MNIST: a rich condition meets a compact target (paper Section 4).

A 4x4 grid of real MNIST digits (128x128) is the condition; the target is the 20-token text
[BOS, 16 digits row-major, EOS, PAD, PAD] as learned embeddings x1 in R^{20 x d}. A CNN turns
the grid into condition tokens; a bidirectional Transformer over [condition tokens, x_t tokens]
predicts the velocity. Loss: v-MSE + 2 * CE(logits(x1_hat)), x1_hat = x_t + (1 - t) v.

Study:
  - schedules (uniform, Beta(0.5, 1), pure noise): exact match and token accuracy at fs=1 and
    fs=10, and the fixed-time v-MSE profile on the test grids;
  - (a) the CNN encoder at three widths; (b) a bigger decoder with the weakest encoder.

Paper coordinate: t = 0 is noise, t = 1 is data. The target is one sequence per query, so the
execution knobs r and H of the VLA tables do not apply (null in results.json).

    python recipes/mnist_image_to_text/train.py preset=ci|cpu|paper out_dir=...
    python -m torchrl_flowvla.experiments.mnist_image_to_text preset=ci|cpu|paper out_dir=...   # the same
"""

from __future__ import annotations

import json
import time

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModule

import torchrl_flowvla.experiments.flow_schemas  # noqa: F401  (registers the schema)
from torchrl_flowvla.components import (
    ConvImageEncoder,
    EulerSampler,
    TokenEmbedding,
    TokenFlowMatchingLoss,
    TransformerVelocityHead,
    check_flow_steps,
    schedule_spec,
    velocity_profile,
)
from torchrl_flowvla.components.keys import CONDITION, FLOW_TIME, NOISE, SAMPLE, VELOCITY
from torchrl_flowvla.data.mnist import (
    DIGIT_SLICE,
    GRID_CELLS,
    SEQ_LEN,
    VOCAB_SIZE,
    MnistGrids,
    digits_to_tokens,
    load_mnist,
    split_digit_pool,
)
from torchrl_flowvla.evaluation.statistics import sequence_accuracy
from torchrl_flowvla.experiments.mnist_report import plot_figures, write_summary
from torchrl_flowvla.experiments.recipe import Run, recipe_main
from torchrl_flowvla.io import (
    digest,
    result_row,
    write_json,
)
from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.sources import EpochBatches
from torchrl_flowvla.training.trainer import Trainer

IMAGE = ("observation", "image")
X1_HAT = ("flow", "x1_hat")


# -- setup ------------------------------------------------------------------------------------
def validate(cfg: DictConfig) -> None:
    """Fails before any work on a bad config value, naming it."""
    for s in list(cfg.schedules) + [cfg.ablation.schedule]:
        schedule_spec(s)
    for fs in cfg.eval.flow_steps:
        check_flow_steps(fs)
    for key in ("n_train", "n_test"):
        if int(cfg.data[key]) < 1:
            raise ValueError(f"data.{key} must be >= 1, got {cfg.data[key]!r}")
    for key in ("epochs", "batch_size"):
        if int(cfg.train[key]) < 1:
            raise ValueError(f"train.{key} must be >= 1, got {cfg.train[key]!r}")
    if cfg.model.d_model % cfg.model.heads:
        raise ValueError(
            f"model.d_model={cfg.model.d_model} must be divisible by model.heads={cfg.model.heads}"
        )
    if len(cfg.ablation.encoder_widths) < 1 or min(cfg.ablation.encoder_widths) < 1:
        raise ValueError(
            f"ablation.encoder_widths must be positive, got {list(cfg.ablation.encoder_widths)}"
        )
    # in epochs: the step counts are known once the data is loaded
    trainer_config(cfg, int(cfg.train.epochs), int(cfg.train.warmup_epochs), seed=0)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={cfg.device!r} but CUDA is not available")


def trainer_config(cfg, steps: int, warmup_steps: int, *, seed: int) -> TrainerConfig:
    """The Trainer's config from ``cfg.train`` (bf16 with ``train.amp=bf16``)."""
    return TrainerConfig.from_section(
        cfg.train,
        steps=steps,
        warmup_steps=warmup_steps,
        seed=seed,
    )


def make_data(cfg):
    """Train/test grids from DISJOINT digit pools; tokens [G, 20]."""
    images, labels = load_mnist(cfg.data.data_dir)
    gen = torch.Generator().manual_seed(int(cfg.data.seed))
    train_ids, test_ids = split_digit_pool(len(labels), cfg.data.test_fraction, generator=gen)
    train = MnistGrids(images, labels, train_ids, int(cfg.data.n_train), generator=gen)
    test = MnistGrids(images, labels, test_ids, int(cfg.data.n_test), generator=gen)
    for grids in (train, test):
        grids.data["tokens"] = digits_to_tokens(grids.data["labels"])
    return train, test


def make_model(cfg, run: dict, device):
    m = cfg.model
    d = int(m.d_model)
    encoder = TensorDictModule(
        ConvImageEncoder(1, int(run["encoder_width"]), d, n_down=int(m.encoder_downsamples)),
        in_keys=[IMAGE],
        out_keys=[CONDITION],
    )
    head = TransformerVelocityHead(
        SEQ_LEN,
        d,
        condition_dim=d,
        d_model=d,
        depth=int(run["depth"]),
        heads=int(m.heads),
        mlp_dim=int(run["mlp_dim"]),
        dropout=float(m.dropout),
    )
    velocity = TensorDictModule(head, in_keys=[SAMPLE, FLOW_TIME, CONDITION], out_keys=[VELOCITY])
    embedding = TokenEmbedding(VOCAB_SIZE, d)
    if m.aligned_positions:
        # Digit token k and grid cell k start from the same (unit-variance) position code, so
        # attention can route cell k to output k from the first step. Both stay learned.
        code = torch.randn(
            GRID_CELLS * GRID_CELLS, d, generator=torch.Generator().manual_seed(int(cfg.train.seed))
        )
        with torch.no_grad():
            encoder.module.pos.copy_(code)
            head.pos[DIGIT_SLICE].copy_(code)
    return encoder.to(device), velocity.to(device), embedding.to(device)


def plan_runs(cfg) -> list[dict]:
    """Every training run of the study, deduplicated (a run may serve several panels)."""
    m, runs = cfg.model, {}

    def add(schedule, width, depth, mlp_dim, role):
        spec = schedule_spec(schedule)
        key = (spec, int(width), int(depth), int(mlp_dim))
        run = runs.setdefault(
            key,
            {
                "schedule": spec,
                "encoder_width": int(width),
                "depth": int(depth),
                "mlp_dim": int(mlp_dim),
                "roles": [],
            },
        )
        run["roles"].append(role)

    for s in cfg.schedules:
        add(s, m.encoder_width, m.depth, m.mlp_dim, "schedule")
    for w in cfg.ablation.encoder_widths:
        add(cfg.ablation.schedule, w, m.depth, m.mlp_dim, "encoder_width")
    weakest = min(cfg.ablation.encoder_widths)
    add(
        cfg.ablation.schedule,
        weakest,
        cfg.ablation.big_decoder.depth,
        cfg.ablation.big_decoder.mlp_dim,
        "big_decoder",
    )
    for run in runs.values():
        run["name"] = (
            f"{run['schedule']}_w{run['encoder_width']}_L{run['depth']}_mlp{run['mlp_dim']}".replace(
                " ", ""
            )
            .replace("(", "-")
            .replace(")", "")
            .replace(",", "-")
        )
    return list(runs.values())


# -- train / evaluate one run -------------------------------------------------------------------
def train_run(cfg, run, train, device, logger):
    seed = int(cfg.train.seed)
    torch.manual_seed(seed)
    gen = torch.Generator(device=device).manual_seed(seed)
    encoder, velocity, embedding = make_model(cfg, run, device)
    loss_module = TokenFlowMatchingLoss(
        velocity,
        embedding,
        run["schedule"],
        condition_encoder=encoder,
        ce_weight=cfg.train.ce_weight,
        generator=gen,
    )
    bs = int(cfg.train.batch_size)
    source = EpochBatches(train.data.select(IMAGE, "tokens"), bs, seed=seed + 1, device=device)
    total = source.steps_per_epoch * int(cfg.train.epochs)
    trainer = Trainer(
        loss_module,
        loss_module.parameters(),
        source,
        trainer_config(
            cfg, total, source.steps_per_epoch * int(cfg.train.warmup_epochs), seed=seed
        ),
        logger=logger,
        device=device,
        prefetch=False,
    )
    trainer.fit()  # raises FloatingPointError on a non-finite loss
    return loss_module, encoder, velocity, embedding


@torch.no_grad()
def decode_accuracy(cfg, encoder, velocity, embedding, test, device) -> dict[int, dict]:
    """Exact match (all 16 digits right) and token accuracy at each fs; one shared noise draw."""
    for m in (encoder, velocity, embedding):
        m.eval()
    d = embedding.dim
    gen = torch.Generator().manual_seed(12345)
    x0 = torch.randn(len(test), SEQ_LEN, d, generator=gen)
    labels = test.data["labels"]
    out = {}
    for fs in cfg.eval.flow_steps:
        sampler = EulerSampler(
            velocity, (SEQ_LEN, d), condition_encoder=encoder, fs=int(fs), out_key=X1_HAT
        )
        preds = []
        for start in range(0, len(test), int(cfg.eval.batch_size)):
            sl = slice(start, start + int(cfg.eval.batch_size))
            td = test.data[sl].select(IMAGE).to(device)
            td.set(NOISE, x0[sl].to(device))
            logits = embedding.logits(sampler(td).get(X1_HAT).float())
            preds.append(logits.argmax(-1).cpu())
        digits = torch.cat(preds)[:, DIGIT_SLICE]
        out[int(fs)] = sequence_accuracy(digits, labels)
    return out


#: the train keys' names when the committed runs were keyed (since: TrainerConfig's names)
LEGACY_TRAIN_KEYS = {"final_lr": "min_lr", "clip_grad": "grad_clip"}
#: train keys written out since then, at the values those runs trained with
ADDED_TRAIN_KEYS = {"betas": [0.9, 0.999], "ema_decay": None, "amp": None, "compile": False}


def config_hash(cfg, run) -> str:
    """A run's cache key. The train section is hashed as it was written when the committed
    runs were keyed (its old key names; the keys added since left out at their old values),
    so they keep their keys."""
    keep = {
        k: OmegaConf.to_container(cfg[k], resolve=True) for k in ("data", "model", "train", "eval")
    }
    keep["train"] = {
        LEGACY_TRAIN_KEYS.get(k, k): v
        for k, v in keep["train"].items()
        if not (k in ADDED_TRAIN_KEYS and v == ADDED_TRAIN_KEYS[k])
    }
    keep["run"] = {k: v for k, v in run.items() if k != "roles"}
    return digest(keep, 16)


@recipe_main("mnist_image_to_text", validate)
def main(cfg: DictConfig, recipe_run: Run) -> None:
    device, out_dir, logger = recipe_run.device, recipe_run.out_dir, recipe_run.logger
    (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    train, test = make_data(cfg)
    t_grid = torch.linspace(0, 1, int(cfg.eval.t_points))
    runs = plan_runs(cfg)
    print(f"{len(runs)} training runs: {[r['name'] for r in runs]}")
    results, rows = {}, []
    for run in runs:
        run_file = out_dir / "runs" / f"{run['name']}.json"
        key = config_hash(cfg, run)
        if cfg.resume and run_file.exists():
            cached = json.loads(run_file.read_text())
            if cached.get("config_hash") == key:
                print(f"reusing finished run {run['name']}")
                results[run["name"]] = cached
                continue
        t0 = time.time()
        loss_module, encoder, velocity, embedding = train_run(cfg, run, train, device, logger)
        prof = velocity_profile(
            loss_module,
            test.data.select(IMAGE, "tokens").to(device),
            t_grid,
            batch_size=int(cfg.eval.batch_size),
            generator=torch.Generator().manual_seed(7),
        )
        acc = decode_accuracy(cfg, encoder, velocity, embedding, test, device)
        results[run["name"]] = {
            "config_hash": key,
            "run": run,
            "train_time_s": time.time() - t0,
            "v_mse": prof["v_mse"].tolist(),
            "accuracy": {str(k): v for k, v in acc.items()},
        }
        write_json(run_file, results[run["name"]])
    for run in runs:
        res = results[run["name"]]
        fields = dict(
            schedule=run["schedule"],
            seed=int(cfg.train.seed),
            encoder_width=run["encoder_width"],
            decoder_depth=run["depth"],
            decoder_mlp_dim=run["mlp_dim"],
            roles=run["roles"],
        )
        rows.append(
            result_row("mnist_image_to_text", "v_mse", res["v_mse"], t=t_grid.tolist(), **fields)
        )
        for fs, acc in res["accuracy"].items():
            for metric, value in acc.items():
                rows.append(result_row("mnist_image_to_text", metric, value, fs=int(fs), **fields))
    elapsed = recipe_run.elapsed
    recipe_run.write_results(rows)
    write_summary(
        cfg, runs, results, t_grid.tolist(), out_dir / "summary.md", elapsed, recipe_run.preset
    )
    plot_figures(cfg, runs, results, t_grid.tolist(), out_dir)
    print(f"wrote {out_dir}/results.json, summary.md and figures in {elapsed:.0f} s")


if __name__ == "__main__":
    main()
