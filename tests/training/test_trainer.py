"""The Trainer: config checks, LR schedule, EMA, atomic checkpoints, bit-identical resume,
refusal of unsafe/other checkpoints, prefetching, and DDP gradient averaging (gloo)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_flowvla.components import FlowMatchingLoss, MLPVelocityHead
from torchrl_flowvla.components.keys import FLOW_TIME, SAMPLE, VELOCITY
from torchrl_flowvla.training.checkpoint import CheckpointError, load_checkpoint
from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.trainer import Trainer


class Source:
    """2-D targets from its own generator; the state is the generator's."""

    def __init__(self, seed=0, batch=32):
        self.generator = torch.Generator().manual_seed(seed)
        self.batch = batch

    def sample(self):
        x = torch.randn(self.batch, 2, generator=self.generator) * 0.5 + 2.0
        return TensorDict({"action": x}, [self.batch])

    def state_dict(self):
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state):
        self.generator.set_state(state["generator"])


def make(tmp_path=None, seed=0, steps=20, **kwargs):
    torch.manual_seed(seed)
    head = MLPVelocityHead((2,), hidden_dim=16, depth=2, time_dim=8)
    velocity = TensorDictModule(head, in_keys=[SAMPLE, FLOW_TIME], out_keys=[VELOCITY])
    loss = FlowMatchingLoss(velocity, "uniform", generator=torch.Generator().manual_seed(seed))
    kwargs = {"warmup_steps": min(5, steps), **kwargs}
    cfg = TrainerConfig(
        steps=steps, lr=1e-2, final_lr=1e-3, checkpoint_every=5, log_every=5, **kwargs
    )
    return Trainer(
        loss,
        head.parameters(),
        Source(seed),
        cfg,
        model=head,
        out_dir=tmp_path,
        progress=False,
        extra={"model": {"hidden_dim": 16}},
    ), head


def flat(module):
    return torch.cat([p.detach().flatten() for p in module.state_dict().values()])


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"lr": 0.0}, "lr must be > 0"),
        ({"lr": -1e-3}, "lr must be > 0"),
        ({"warmup_steps": 50}, "warmup_steps \\(50\\) is longer than training"),
        ({"ema_decay": 1.0}, "ema_decay must be in \\(0, 1\\)"),
        ({"ema_decay": 0.0}, "ema_decay must be in \\(0, 1\\)"),
        ({"amp": "fp8"}, "amp must be one of"),
        ({"grad_accum": 0}, "grad_accum must be > 0"),
    ],
)
def test_config_refuses_bad_values(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        TrainerConfig(steps=10, **{"warmup_steps": 2, **kwargs})


def test_warmup_cosine_and_group_multipliers():
    torch.manual_seed(0)
    a, b = nn.Linear(2, 2), nn.Linear(2, 2)
    cfg = TrainerConfig(steps=10, lr=1.0, final_lr=0.1, warmup_steps=4, ema_decay=None)
    groups = [{"params": a.parameters(), "lr_mult": 0.1, "name": "enc"}, {"params": b.parameters()}]
    trainer = Trainer(nn.Module(), groups, Source(), cfg, progress=False)
    lrs = []
    for _ in range(10):
        lrs.append([g["lr"] for g in trainer.optimizer.param_groups])
        trainer.optimizer.step()
        trainer.scheduler.step()
    assert lrs[0] == pytest.approx([0.025, 0.25])  # (step + 1) / warmup of each group's peak
    assert lrs[3] == pytest.approx([0.1, 1.0])
    assert lrs[-1][1] < lrs[5][1] and lrs[-1][1] >= 0.1
    assert all(lo == pytest.approx(hi * 0.1) for lo, hi in lrs)


def test_ema_is_the_exponential_average():
    trainer, head = make(steps=2, ema_decay=0.9)
    snapshots = []
    trainer.on_step = lambda step, metrics: snapshots.append(flat(head).clone())
    trainer.fit()
    ema = flat(trainer.inference_model())
    assert torch.allclose(ema, 0.9 * snapshots[0] + 0.1 * snapshots[1], atol=1e-6)
    assert not torch.allclose(ema, flat(head))


def test_checkpoints_are_kept_and_resume_is_bit_identical(tmp_path):
    full, full_head = make(tmp_path / "full")
    full.fit()
    ckpts = sorted((tmp_path / "full" / "checkpoints").glob("ckpt-*.pt"))
    assert [p.name for p in ckpts] == ["ckpt-00000015.pt", "ckpt-00000020.pt"]  # keep_last 2
    assert (tmp_path / "full" / "checkpoints" / "last").read_text() == "ckpt-00000020.pt"
    part, _ = make(tmp_path / "part")
    part.fit(stop_after=12)  # "killed" after 12 steps: the last checkpoint is step 10
    resumed, resumed_head = make(tmp_path / "part")
    assert resumed.resume() == 10
    ckpt10 = torch.load(tmp_path / "part" / "checkpoints" / "ckpt-00000010.pt", weights_only=True)
    assert ckpt10["train_seconds"] > 0 and resumed.train_seconds == ckpt10["train_seconds"]
    resumed.fit()
    assert resumed.train_seconds > ckpt10["train_seconds"]  # the resumed leg adds to the first
    assert torch.equal(flat(resumed_head), flat(full_head))
    assert torch.equal(flat(resumed.inference_model()), flat(full.inference_model()))


def test_resume_refuses_missing_corrupt_unsafe_and_other_checkpoints(tmp_path):
    trainer, _ = make(tmp_path / "a")
    with pytest.raises(CheckpointError, match="holds no checkpoint"):
        trainer.resume()
    trainer.fit(stop_after=5)
    other, _ = make(tmp_path / "a", steps=30)
    with pytest.raises(CheckpointError, match="trainer.steps: checkpoint 20 != now 30"):
        other.resume()
    path = trainer.last_checkpoint()
    ckpt = torch.load(path, weights_only=True)
    ckpt["rng"]["evil"] = os.system  # a pickled callable
    torch.save(ckpt, path)
    with pytest.raises(CheckpointError, match="refusing to unpickle code"):
        load_checkpoint(path)
    path.write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        trainer.resume()


def test_a_checkpoint_from_before_a_later_field_resumes_at_its_default(tmp_path):
    trainer, _ = make(tmp_path / "a")
    trainer.fit(stop_after=5)
    path = trainer.last_checkpoint()
    ckpt = torch.load(path, weights_only=True)
    assert "tune_malloc" not in ckpt["config"]["trainer"]  # never part of the identity
    del ckpt["config"]["trainer"]["fused_optimizer"]  # as written before the field existed
    ckpt["config"]["trainer"]["tune_malloc"] = False  # as written while it was in it
    torch.save(ckpt, path)
    assert make(tmp_path / "a")[0].resume() == 5
    assert make(tmp_path / "a", tune_malloc=False)[0].resume() == 5  # the host's, not the run's
    assert make(tmp_path / "a", keep_every=5)[0].resume() == 5  # which files stay, not weights
    with pytest.raises(CheckpointError, match="fused_optimizer: checkpoint False != now True"):
        make(tmp_path / "a", fused_optimizer=True)[0].resume()


def test_prefetch_does_not_change_the_batches():
    on, head_on = make()
    on.prefetch = True
    on.fit()
    off, head_off = make()
    off.prefetch = False
    off.fit()
    assert torch.equal(flat(head_on), flat(head_off))


def test_non_finite_loss_stops_with_a_clear_error():
    trainer, _ = make()
    trainer.source.sample = lambda: TensorDict({"action": torch.full((4, 2), float("inf"))}, [4])
    with pytest.raises(FloatingPointError, match="non-finite loss"):
        trainer.fit()


DDP_SCRIPT = textwrap.dedent(
    """
    import os, sys, torch
    import torch.distributed as dist
    from torch import nn
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule
    from torchrl_flowvla.components import FlowMatchingLoss, MLPVelocityHead
    from torchrl_flowvla.components.keys import FLOW_TIME, SAMPLE, VELOCITY
    from torchrl_flowvla.training.config import TrainerConfig
    from torchrl_flowvla.training.trainer import Trainer

    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    if world > 1:
        dist.init_process_group("gloo")
    torch.manual_seed(0)
    head = MLPVelocityHead((2,), hidden_dim=16, depth=2, time_dim=8)
    velocity = TensorDictModule(head, in_keys=[SAMPLE, FLOW_TIME], out_keys=[VELOCITY])
    loss = FlowMatchingLoss(velocity, "uniform")
    g = torch.Generator().manual_seed(1)
    x, t, x0 = torch.randn(8, 2, generator=g), torch.rand(8, generator=g), torch.randn(8, 2, generator=g)
    rows = slice(None) if world == 1 else slice(4 * rank, 4 * rank + 4)
    loss.sample_time = lambda td: t[rows]
    loss.sample_noise = lambda x1: x0[rows]

    class One:
        def sample(self):
            return TensorDict({"action": x[rows]}, [x[rows].shape[0]])

    cfg = TrainerConfig(steps=1, lr=1e-3, warmup_steps=0, clip_grad=None, ema_decay=None)
    trainer = Trainer(loss, head.parameters(), One(), cfg, progress=False, prefetch=False)
    grads = {}
    trainer.optimizer.step = lambda: grads.update(
        {n: p.grad.clone() for n, p in head.named_parameters()}
    )
    trainer.fit()
    if rank == 0:
        torch.save(grads, sys.argv[1])
    if world > 1:
        dist.barrier()  # both ranks done before teardown (gloo can abort a rank torn down early)
        dist.destroy_process_group()
    """
)


def test_ddp_two_processes_average_to_the_full_batch_gradient(tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    single = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "one.pt")], env=env, capture_output=True
    )
    assert single.returncode == 0, single.stderr.decode()[-2000:]
    # --standalone: a local rendezvous on a free port (a fixed port can still be in TIME_WAIT)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    torchrun += [str(script), str(tmp_path / "two.pt")]
    double = subprocess.run(torchrun, env=env, capture_output=True, timeout=240)
    assert double.returncode == 0, double.stderr.decode()[-2000:]
    one, two = torch.load(tmp_path / "one.pt"), torch.load(tmp_path / "two.pt")
    assert one.keys() == two.keys()
    for name in one:
        assert torch.allclose(one[name], two[name], atol=1e-6), name


def test_grad_accumulation_averages_the_micro_batches():
    # two accumulated micro-batches give the gradient of their mean loss
    trainer, head = make(steps=1, grad_accum=2, clip_grad=None, ema_decay=None, warmup_steps=0)
    g = torch.Generator().manual_seed(5)
    t, x0 = torch.rand(32, generator=g), torch.randn(32, 2, generator=g)
    loss = trainer.loss_module
    loss.sample_time = lambda td: t
    loss.sample_noise = lambda x1: x0
    seen, grads = [], {}
    draw = trainer.source.sample

    def record():
        seen.append(draw())
        return seen[-1]

    trainer.source.sample = record
    trainer.optimizer.step = lambda: grads.update(
        {n: p.grad.clone() for n, p in head.named_parameters()}
    )
    trainer.fit()
    assert len(seen) == 2 and not torch.equal(seen[0]["action"], seen[1]["action"])
    head.zero_grad()
    ((loss(seen[0])["loss_flow"] + loss(seen[1])["loss_flow"]) / 2).backward()
    for name, p in head.named_parameters():
        assert torch.allclose(grads[name], p.grad, atol=1e-6), name


def test_from_section_reads_the_field_names_and_leaves_the_rest():
    section = {"lr": 2e-3, "final_lr": 0.0, "clip_grad": None, "betas": [0.9, 0.999],
               "batch_size": 64, "epochs": 3}  # fmt: skip
    cfg = TrainerConfig.from_section(section, steps=10, warmup_steps=0, seed=4)
    assert (cfg.lr, cfg.final_lr, cfg.clip_grad, cfg.betas) == (2e-3, 0.0, None, (0.9, 0.999))
    assert (cfg.steps, cfg.warmup_steps, cfg.seed, cfg.ema_decay) == (10, 0, 4, 0.99)
    with pytest.raises(ValueError, match="final_lr must be >= 0, got final_lr=-1"):
        TrainerConfig.from_section({"final_lr": -1}, steps=10)
