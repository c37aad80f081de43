"""Training batches of action chunks from a demo source (:class:`ChunkLoader`, with the
training-time image augmentation), and the held-out episode split (:func:`split_episodes`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.collectors.utils import split_trajectories
from torchrl.data import (
    SliceSampler,
    TensorDictReplayBuffer,
)
from torchrl.envs import ActionChunkTransform

from torchrl_flowvla._checks import is_int, is_real
from torchrl_flowvla.io import DatasetError


@runtime_checkable
class StepSource(Protocol):
    """What a :class:`ChunkLoader` reads of a demo dataset: its steps back to back in
    ``storage`` and its ``manifest`` (the layout is in :mod:`torchrl_flowvla.data.source`,
    whose :class:`~torchrl_flowvla.data.source.DemoSource` adds the loader itself)."""

    path: Path
    storage: object
    manifest: dict
    norm_stats: dict

    def __len__(self) -> int: ...

    def instruction(self, tid: int) -> str: ...


SAMPLING_MODES = ("steps", "episodes")
#: the stored camera keys that training-time augmentation touches
CAMERA_STORAGE_KEYS = (("observation", "image"), ("observation", "wrist_image"))


@dataclasses.dataclass
class LoaderOptions:
    """The :class:`ChunkLoader`'s sampling and augmentation options: the one list of them
    (the recipe's ``data`` section inherits these fields; :data:`LOADER_OPTIONS` names
    them). See :class:`ChunkLoader` for what each does."""

    #: training-time DrQ random shift, pixels (0: off); never at evaluation
    random_shift: int = 0
    #: training-time brightness/contrast jitter, ``U(1 - j, 1 + j)`` (0: off)
    color_jitter: float = 0.0
    #: decision-step weighting: each episode's first ``early_steps`` steps are drawn
    #: ``early_weight`` times as often (0 or 1: off)
    early_steps: int = 0
    early_weight: float = 1.0

    def check(self, sampling: str = "steps") -> None:
        """Raises ``ValueError`` naming the first bad option (the recipe calls it on its
        config before any data is opened)."""
        if sampling not in SAMPLING_MODES:
            raise ValueError(f"sampling must be one of {SAMPLING_MODES}, got {sampling!r}")
        shift, jitter, steps, weight = (
            self.random_shift, self.color_jitter, self.early_steps, self.early_weight
        )  # fmt: skip
        if not is_int(shift) or shift < 0:
            raise ValueError(f"random_shift must be an integer >= 0, got {shift!r}")
        if not is_real(jitter) or not 0.0 <= jitter < 1.0:
            raise ValueError(f"color_jitter must be a number in [0, 1), got {jitter!r}")
        if not is_int(steps) or steps < 0:
            raise ValueError(f"early_steps must be an integer >= 0, got {steps!r}")
        if not is_real(weight) or not 1.0 <= weight < float("inf"):
            raise ValueError(f"early_weight must be a finite number >= 1, got {weight!r}")
        if steps > 0 and weight != 1.0 and sampling != "steps":
            raise ValueError(
                f"early_steps={steps}, early_weight={weight} need sampling='steps', "
                f"got {sampling!r}"
            )


#: the option names, in :class:`LoaderOptions`' order
LOADER_OPTIONS = tuple(f.name for f in dataclasses.fields(LoaderOptions))


def augment_images(
    images: torch.Tensor, shift: int, jitter: float, generator: torch.Generator
) -> torch.Tensor:
    """uint8 ``[B, C, S, S]`` -> the same, each image randomly shifted by up to ``shift``
    pixels (edge-padded, then cropped back; DrQ) and its brightness and contrast scaled by
    factors from ``U(1 - jitter, 1 + jitter)``; every draw from ``generator``."""
    b, _, h, w = images.shape
    out = images
    if shift:
        padded = torch.nn.functional.pad(out.float(), (shift,) * 4, mode="replicate")
        dy, dx = torch.randint(0, 2 * shift + 1, (2, b), generator=generator)
        rows = (dy[:, None] + torch.arange(h))[:, None, :, None]  # [B, 1, h, 1]
        cols = (dx[:, None] + torch.arange(w))[:, None, None, :]  # [B, 1, 1, w]
        index = torch.arange(b)[:, None, None, None]
        chans = torch.arange(images.shape[1])[None, :, None, None]
        out = padded[index, chans, rows, cols]
    if jitter:
        factors = 1.0 + (torch.rand(2, b, 1, 1, 1, generator=generator) * 2 - 1) * jitter
        x = out.float() * factors[0]  # brightness
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        out = (x - mean) * factors[1] + mean  # contrast
    return out.round().clamp(0, 255).to(torch.uint8)


class ChunkLoader:
    """Samples ``batch_size`` steps with their next ``horizon`` actions.

    ``sampling="steps"`` (default, as LeRobot does): every stored step (of ``episodes``, all by
    default) is equally likely, drawn from the loader's generator and read from the TorchRL
    storage; each chunk gathers the step's next ``horizon``
    actions inside its episode, repeating the last action past the episode's end (as
    TorchRL's ``ActionChunkTransform`` pads) and flagging those entries in ``action_is_pad``.

    ``sampling="episodes"``: a ``SliceSampler`` picks an episode uniformly, then a window in
    it (``span=(False, True)``, so the last steps are drawn too), and ``ActionChunkTransform``
    turns the window into the chunk of its first step. Short episodes are then over-sampled
    (goal/6 holds 37% of the steps of a goal/6 + goal/8 set and gets 50% of the samples).

    Each sample is a ``[B]`` tensordict with the step's observation, ``("vla_action",
    "chunk")`` ``[B, H, A]``, ``action_is_pad`` ``[B, H]``, ``language_instruction``,
    ``task_id``, ``episode`` and ``step``. The loader owns a ``torch.Generator``
    (:attr:`generator`; its state can be checkpointed) and never touches the global RNG.

    Training-time image augmentation (off by default; a loader with both off draws exactly
    what it drew before they existed), per sample and per camera, from the same generator,
    so a resumed run stays bit-identical:

    - ``random_shift=p``: DrQ's random shift, the image padded by ``p`` pixels (edge
      replication), then cropped back to its size at a random offset;
    - ``color_jitter=j``: brightness and contrast, each scaled by a factor drawn from
      ``U(1 - j, 1 + j)``.

    The held-out and evaluation paths build their own loaders without them.

    Decision-step weighting (off by default; ``sampling="steps"`` only): with
    ``early_steps=k`` and ``early_weight=w``, each of the first ``k`` steps of every episode
    is drawn ``w`` times as often as a later step. In closed loop the first chunks are
    decided from the images alone (nothing has moved yet), while every later step's chunk
    can be read from the gripper's progress; this puts more of the gradient on the former.
    Off (``k == 0`` or ``w == 1``) the loader draws exactly what it drew before the option.

    ``privileged_targets=True`` (a tabletop dataset; ``sampling="steps"``) adds
    ``("privileged", "target_xy")`` ``[B, 2]``: the table position (metres) at the episode's
    start of the object its instruction names (the task's first object), from the episode's
    init state; the label of ``FlowVLAConfig.aux_target_weight``. It draws nothing from the
    generator, so the batches are otherwise the same.
    """

    def __init__(
        self,
        demos: StepSource,
        horizon: int,
        batch_size: int,
        *,
        seed: int | None = None,
        sampling: str = "steps",
        episodes: Sequence[int] | None = None,
        random_shift: int = 0,
        color_jitter: float = 0.0,
        early_steps: int = 0,
        early_weight: float = 1.0,
        privileged_targets: bool = False,
    ):
        if not isinstance(privileged_targets, bool):
            raise TypeError(f"privileged_targets must be a bool, got {privileged_targets!r}")
        if privileged_targets and sampling != "steps":
            raise ValueError(f"privileged_targets=True needs sampling='steps', got {sampling!r}")
        if not is_int(horizon) or not is_int(batch_size) or horizon < 1 or batch_size < 1:
            raise ValueError(
                f"horizon and batch_size must be integers >= 1, got {horizon!r}, {batch_size!r}"
            )
        LoaderOptions(random_shift, color_jitter, early_steps, early_weight).check(sampling)
        self.random_shift, self.color_jitter = int(random_shift), float(color_jitter)
        weighted = early_steps > 0 and early_weight != 1.0
        self.horizon, self.batch_size, self.sampling = int(horizon), int(batch_size), sampling
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(int(seed))
        else:
            self.generator.seed()
        self.storage = demos.storage
        self.instructions = {int(k): v for k, v in demos.manifest["instructions"].items()}
        rows = demos.manifest["episodes"]
        if episodes is not None:
            wanted = {int(e) for e in episodes}
            unknown = sorted(wanted - {r["episode"] for r in rows})
            if unknown or not wanted:
                raise ValueError(f"episodes must name stored episodes, got unknown {unknown[:5]}")
            if sampling != "steps":
                raise ValueError("an episode subset needs sampling='steps'")
            rows = [r for r in rows if r["episode"] in wanted]
        self.episodes = [r["episode"] for r in rows]
        if sampling == "steps":
            end = torch.zeros(len(demos), dtype=torch.int64)
            for row in demos.manifest["episodes"]:
                end[row["start"] : row["start"] + row["length"]] = row["start"] + row["length"]
            self._episode_end = end
            self._actions = demos.storage[: len(demos)]["action"]
            # every step of the chosen episodes is equally likely (LeRobot's sampling)
            self._steps = torch.cat(
                [torch.arange(r["start"], r["start"] + r["length"]) for r in rows]
            )
            self._targets = target_table(demos) if privileged_targets else None
            self._weights = None  # uniform over steps: torch.randint, as before the option
            if weighted:
                in_episode = torch.cat([torch.arange(r["length"]) for r in rows])
                self._weights = torch.where(
                    in_episode < int(early_steps), float(early_weight), 1.0
                ).double()
        else:
            self.buffer = TensorDictReplayBuffer(
                storage=demos.storage,
                sampler=SliceSampler(
                    slice_len=self.horizon,
                    traj_key="episode",
                    span=(False, True),
                    strict_length=False,
                    cache_values=True,
                ),
                batch_size=self.batch_size * self.horizon,
                generator=self.generator,
            )
            self.chunk = ActionChunkTransform(chunk_size=self.horizon)

    def sample(self) -> TensorDict:
        if self.sampling == "steps":
            batch = self._sample_steps()
        else:
            rows, have = [], 0
            while have < self.batch_size:  # a window may come back empty (start past the end)
                chunked = self._sample_windows()
                rows.append(chunked)
                have += chunked.shape[0]
            batch = torch.cat(rows)[: self.batch_size]
        batch["language_instruction"] = NonTensorStack(
            *(self.instructions[int(t)] for t in batch["task_id"])
        )
        if self.random_shift or self.color_jitter:
            for key in CAMERA_STORAGE_KEYS:
                if key in batch.keys(True, True):
                    batch[key] = augment_images(
                        batch[key], self.random_shift, self.color_jitter, self.generator
                    )
        return batch

    def _sample_steps(self) -> TensorDict:
        if self._weights is None:
            pick = torch.randint(len(self._steps), (self.batch_size,), generator=self.generator)
        else:
            pick = torch.multinomial(
                self._weights, self.batch_size, replacement=True, generator=self.generator
            )
        index = self._steps[pick]
        batch = self.storage[index]
        offsets = index.unsqueeze(-1) + torch.arange(self.horizon)  # [B, H]
        last = (self._episode_end[index] - 1).unsqueeze(-1)
        batch["action_is_pad"] = offsets > last
        batch["vla_action", "chunk"] = self._actions[torch.minimum(offsets, last)]
        if self._targets is not None:
            batch["privileged", "target_xy"] = self._targets[batch["episode"].reshape(-1)]
        return batch.exclude(("next", "truncated"))

    def _sample_windows(self) -> TensorDict:
        flat = self.buffer.sample().exclude("index")
        # a window ends where the sampler truncated it or where its episode is done
        flat["next", "window_end"] = flat["next", "truncated"] | flat["next", "done"]
        windows = split_trajectories(flat, done_key="window_end")  # [B', <=H], zero-padded
        windows = windows[windows["mask"][:, 0]].exclude("mask")  # drop all-padding rows
        if windows.shape[1] < self.horizon:  # every window was cut by its episode's end
            pad = (
                windows[:, :1]
                .apply(torch.zeros_like)
                .expand(windows.shape[0], self.horizon - windows.shape[1])
                .clone()
            )
            windows = torch.cat([windows, pad], dim=1)
        first = self.chunk(windows)[:, 0]
        return first.exclude("collector", ("next", "truncated"), ("next", "window_end"))

    def __iter__(self):
        while True:
            yield self.sample()

    def state_dict(self) -> dict:
        """The generator state: a checkpoint resumes the exact batch sequence."""
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


def target_table(demos: StepSource) -> torch.Tensor:
    """``[max episode + 1, 2]`` float32: each stored episode's named object's table position
    (metres) at its start, from its task's init-state stream (a tabletop dataset only)."""
    from torchrl_flowvla.envs import get_task
    from torchrl_flowvla.envs.perturbations import init_state_salt
    from torchrl_flowvla.envs.suites import make_init_states

    config, rows = demos.manifest["config"], demos.manifest["episodes"]
    if "init_set" not in config or not all("init_index" in r for r in rows):
        raise DatasetError(
            f"{demos.path}: privileged targets need a tabletop dataset (its episodes' init "
            "states); this one has no init_set"
        )
    salt = init_state_salt(config["init_set"])
    by_task: dict[tuple[str, int], list[dict]] = {}
    for row in rows:
        by_task.setdefault((row["suite"], int(row["task"])), []).append(row)
    table = torch.zeros(max(r["episode"] for r in rows) + 1, 2)
    for (suite, task), group in by_task.items():
        states = make_init_states(
            get_task(suite, task, int(config.get("suite_version", 1))),
            max(r["init_index"] for r in group) + 1,
            salt=salt,
        )
        for row in group:
            table[row["episode"]] = torch.as_tensor(states[row["init_index"], :2])
    return table


def split_episodes(
    demos: StepSource,
    holdout: float,
    *,
    seed: int = 0,
    tasks: Iterable[tuple[str, int]] | None = None,
):
    """Whole episodes held out for validation: ``round(holdout * n)`` of each task's ``n``
    episodes (at least one when ``holdout > 0``), chosen by a seeded permutation. With
    ``tasks`` (``(suite, task)`` pairs) only those tasks' episodes are used.
    Returns ``(train_episode_ids, heldout_episode_ids)``."""
    if not 0.0 <= holdout < 1.0:
        raise ValueError(f"holdout must be in [0, 1), got {holdout!r}")
    keep = None if tasks is None else {(str(s), int(t)) for s, t in tasks}
    by_task: dict[int, list[int]] = {}
    for row in demos.manifest["episodes"]:
        if keep is not None and (row["suite"], row["task"]) not in keep:
            continue
        by_task.setdefault(row["task_id"], []).append(row["episode"])
    if not by_task:
        raise DatasetError(f"{demos.path} holds no episodes of the tasks {sorted(keep or ())}")
    g = torch.Generator().manual_seed(int(seed))
    train, held = [], []
    for tid in sorted(by_task):
        eps = by_task[tid]
        k = 0 if holdout == 0 else max(1, round(holdout * len(eps)))
        if k >= len(eps):
            raise ValueError(f"task_id {tid} has {len(eps)} episodes: cannot hold out {k}")
        order = torch.randperm(len(eps), generator=g).tolist()
        held += [eps[i] for i in order[:k]]
        train += [eps[i] for i in order[k:]]
    return sorted(train), sorted(held)
