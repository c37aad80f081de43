"""Does a trained tabletop policy's camera encoder know where each object is? A diagnostic
of issue 24's object-suite failure.

The object suite puts four of ten catalogue objects on a random permutation of six slots.
For each catalogue object, a linear probe (multinomial logistic regression, L2) reads its
slot (six classes, chance 1/6) from the first frame's features of a scene that holds it;
it is fit on the scenes of the demo init-state stream and scored on the evaluation
stream's (layouts the policy may never have seen). Features: the raw agentview pixels
(average-pooled to 16x16), and the agentview camera tokens of each policy named (and of
the same architecture at its random initialization); for a policy with
``language_keypoints``, its agentview keypoint tokens too (if the instruction's keypoints
go to the named object, they give the target's slot and little of a distractor's). If the pixels give the slot and a
trained encoder's tokens do not, the encoder threw the localization away; if both do, the
failure is downstream (the head's use of them).

    python scripts/slot_probe.py [runs=[RUN_DIR,...]] [scenes=50] [l2=1e-3]
"""

from __future__ import annotations

import time

import numpy as np
import torch
import torch.nn.functional as F

from torchrl_flowvla.cli import script_options
from torchrl_flowvla.envs import get_task, make_env
from torchrl_flowvla.envs.suites import OBJECT_CATALOGUE, OBJECT_SLOTS, TASKS_PER_SUITE
from torchrl_flowvla.policies import FlowVLAPolicy
from torchrl_flowvla.policies.checkpoint import load_policy


def scenes(init_set: str, n: int) -> list[dict]:
    """First frames of ``n`` init states of every object task, with each object's slot."""
    out = []
    slots = np.asarray(OBJECT_SLOTS)
    for k in range(TASKS_PER_SUITE):
        spec = get_task("object", k)
        env = make_env("object", k, image_size=64, init_state_mode="cycle", init_set=init_set)
        for i in range(n):
            td = env.reset()
            state = env.init_states[i]
            where = {}
            for j, obj in enumerate(spec.objects):
                xy = state[4 * j : 4 * j + 2]
                where[(obj.colour, obj.shape)] = int(np.argmin(((slots - xy) ** 2).sum(1)))
            target = (spec.objects[0].colour, spec.objects[0].shape)
            out.append({"td": td, "where": where, "target": target})
        env.close()
    return out


def pixel_features(items: list[dict]) -> torch.Tensor:
    images = torch.stack([s["td"]["observation", "image"].float() / 255 for s in items])
    return F.avg_pool2d(images, 4).flatten(1)


@torch.no_grad()
def token_features(
    policy: FlowVLAPolicy, items: list[dict], *, keypoints: bool = False
) -> torch.Tensor:
    from tensordict import TensorDict

    td = TensorDict.maybe_dense_stack([s["td"] for s in items]).clone()
    out = policy.encoder(td.select(*policy.encoder.in_keys))
    n, k = policy.config.tokens_per_camera, policy.config.language_keypoints
    tokens = out["vla_prefix", "tokens"]
    if keypoints:  # the agentview camera's instruction-chosen keypoint tokens
        return tokens[:, n : n + k].flatten(1)
    return tokens[:, :n].flatten(1)  # the agentview camera's grid tokens


def fit_logistic(x: torch.Tensor, y: torch.Tensor, l2: float):
    """L2-regularized multinomial logistic regression over the six slots (LBFGS)."""
    w = torch.zeros(x.shape[1], len(OBJECT_SLOTS), requires_grad=True)
    b = torch.zeros(len(OBJECT_SLOTS), requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.cross_entropy(x @ w + b, y) + l2 * (w**2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach(), b.detach()


def probe(train_x, train_items, test_x, test_items, l2: float = 1e-3) -> tuple[float, float]:
    """Held-out slot accuracy, averaged over the catalogue objects: ``(as the scene's target,
    as a distractor)``. One probe per object, fit on every scene that holds it."""
    mean, std = train_x.mean(0), train_x.std(0).clamp_min(1e-6)
    train_x, test_x = (train_x - mean) / std, (test_x - mean) / std
    target, other = [], []
    for colour, shape in OBJECT_CATALOGUE:
        key = (colour, shape)
        tr = [(i, s["where"][key]) for i, s in enumerate(train_items) if key in s["where"]]
        w, b = fit_logistic(train_x[[i for i, _ in tr]], torch.tensor([c for _, c in tr]), l2)
        for role, into in ((True, target), (False, other)):
            te = [
                (i, s["where"][key])
                for i, s in enumerate(test_items)
                if key in s["where"] and (s["target"] == key) == role
            ]
            xt, yt = test_x[[i for i, _ in te]], torch.tensor([c for _, c in te])
            into.append(((xt @ w + b).argmax(1) == yt).float().mean().item())
    return float(np.mean(target)), float(np.mean(other))


def main() -> None:
    # runs: tabletop_vla run dirs (OUT/runs/KEY); scenes: init states per task and set
    args = script_options({"runs": [], "scenes": 50, "l2": 1e-3}, __doc__)
    if args.scenes < 1:
        raise SystemExit(f"scenes must be >= 1, got {args.scenes}")
    torch.set_num_threads(1)
    start = time.perf_counter()
    train, test = scenes("demo", args.scenes), scenes("eval", args.scenes)
    print(f"{len(train)} probe-train scenes (demo stream), {len(test)} probe-test (eval stream)")
    print("| features | dims | slot accuracy (chance 0.167): the target | a distractor |")
    print("|---|---|---|---|")

    def row(name, tr, te):
        target, other = probe(tr, train, te, test, args.l2)
        print(f"| {name} | {tr.shape[1]} | {target:.3f} | {other:.3f} |", flush=True)

    row("pixels, 16x16", pixel_features(train), pixel_features(test))
    for run in args.runs:
        policy = load_policy(f"{run}/policy.pt", "cpu").eval()
        fresh = FlowVLAPolicy(policy.config).eval()
        fresh.encoder.state_norm.load_state_dict(policy.encoder.state_norm.state_dict())
        for name, p in ((run, policy), (f"{run} at init", fresh)):
            row(name, token_features(p, train), token_features(p, test))
            if p.config.language_keypoints:
                kp = dict(keypoints=True)
                row(
                    f"{name}: keypoints",
                    token_features(p, train, **kp),
                    token_features(p, test, **kp),
                )
    print(f"({time.perf_counter() - start:.0f} s, one thread)")


if __name__ == "__main__":
    main()
