"""What the golden references pin, computed by today's code: the default policy's
parameters, its loss on a fixed batch, the chunk loader's first batch, and a ci-preset
``tabletop_vla`` training's run key and logged losses.

    python tests/golden/golden.py          # rewrites tests/golden/default_path.json

Run it only in a commit whose message says the default path moves, and why; the tests in
``tests/policies/test_golden.py`` fail on any other change to it."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict

HERE = Path(__file__).parent
GOLDEN = HERE / "default_path.json"
INSTRUCTIONS = ["put the red block on the plate", "lift the blue block"]


def tensor_digest(tensors) -> str:
    h = hashlib.blake2b(digest_size=12)
    for t in tensors:
        t = t.detach().cpu().contiguous()
        h.update(str(t.dtype).encode() + str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def default_policy():
    from torchrl_flowvla.components.encoders import WordTokenizer
    from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy

    torch.manual_seed(0)
    return FlowVLAPolicy(FlowVLAConfig(vocab=WordTokenizer.build_vocab(INSTRUCTIONS)))


def fixed_batch(B: int = 8, H: int = 10) -> TensorDict:
    g = torch.Generator().manual_seed(123)
    return TensorDict(
        {
            "observation": {
                "image": torch.randint(0, 256, (B, 3, 64, 64), dtype=torch.uint8, generator=g),
                "wrist_image": torch.randint(
                    0, 256, (B, 3, 64, 64), dtype=torch.uint8, generator=g
                ),
                "state": torch.randn(B, 8, generator=g),
            },
            "language_instruction": NonTensorStack(*(INSTRUCTIONS * B)[:B]),
            "vla_action": {"chunk": torch.rand(B, H, 4, generator=g) * 2 - 1},
            "action_is_pad": torch.zeros(B, H, dtype=torch.bool),
        },
        [B],
    )


def policy_record() -> dict:
    policy = default_policy()
    loss = policy.loss_module(generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        out = loss(fixed_batch())
    return {
        "parameters": policy.num_parameters(),
        "parameter_digest": tensor_digest(policy.state_dict().values()),
        "loss_flow": float(out["loss_flow"]),
    }


def loader_record(demos_path) -> dict:
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos

    batch = TabletopDemos(demos_path).chunk_loader(10, 16, seed=0).sample()
    return {
        "first_batch": {
            "episode_step": [
                [int(e), int(s)] for e, s in zip(batch["episode"], batch["step"], strict=True)
            ],
            "actions_digest": tensor_digest([batch["vla_action", "chunk"], batch["action_is_pad"]]),
            "state_sum": float(np.round(batch["observation", "state"].double().sum().item(), 6)),
        }
    }


def write_golden_demos(path) -> None:
    from torchrl_flowvla.data.tabletop_demos import write_demos

    write_demos(path, suites=["goal"], tasks=[8], n_per_task=2, progress=False, num_workers=1)


def training_record(out_dir) -> dict:
    """The ci preset of ``tabletop_vla`` trained in ``out_dir`` (its demos written there):
    the run key and each logged step's loss and gradient norm."""
    from torchrl_flowvla.experiments import tabletop
    from torchrl_flowvla.experiments.tabletop.run import train_policy

    cfg = tabletop.compose_config("ci", [], {"out_dir": str(out_dir), "logger": "none"})
    run = train_policy(cfg)
    return {
        "ci_training": {
            "run": run.results["run"],
            "history": [
                {"step": h["step"], "loss": h["loss"], "grad_norm": h["grad_norm"]}
                for h in run.results["history"]
            ],
        }
    }


if __name__ == "__main__":
    import tempfile

    record = policy_record()
    with tempfile.TemporaryDirectory() as tmp:
        write_golden_demos(Path(tmp) / "demos")
        record |= loader_record(Path(tmp) / "demos")
        record |= training_record(Path(tmp) / "ci")
    GOLDEN.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))
