"""``FlowVLAPolicy``: a flow-matching VLA policy that decodes an action chunk in ``fs`` Euler steps.

Paper coordinate: ``t = 0`` is noise, ``t = 1`` is data. A query reads LiberoEnv's canonical
keys, encodes them ONCE into prefix tokens (cameras, instruction, state), caches the
prefix's keys and values in the SimVLA head, integrates ``fs`` Euler steps over the
``H`` action tokens only, and writes ``("vla_action", "chunk")`` ``[B, H, action_dim]``,
unnormalized and clipped to the env's action bounds.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, InitTracker, TensorDictPrimer
from torchrl.modules import MultiStepActorWrapper
from torchrl.modules.vla import VLAWrapperBase

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.components.encoders import (
    CameraEncoder,
    LanguageEncoder,
    StateEncoder,
    TaskTokenizer,
    WordTokenizer,
)
from torchrl_flowvla.components.heads import SimVLAHead
from torchrl_flowvla.components.keys import FLOW_TIME, NOISE, SAMPLE, VELOCITY
from torchrl_flowvla.components.losses import FlowMatchingLoss
from torchrl_flowvla.components.samplers import EulerSampler, check_flow_steps
from torchrl_flowvla.components.time_samplers import TimeSampler
from torchrl_flowvla.policies.config import CAMERA_KEYS, COMPONENTS, FlowVLAConfig

__all__ = [
    "FlowVLAPolicy",
    "FlowVLALoss",
    "SchemaError",
    "make_actor",
    "actor_transforms",
    "PREFIX_TOKENS",
    "PREFIX_MASK",
]

STATE_KEY = ("observation", "state")
INSTRUCTION_KEY = "language_instruction"
CHUNK_KEY = ("vla_action", "chunk")
PREFIX_TOKENS = ("vla_prefix", "tokens")  # [B, Np, D]
PREFIX_MASK = ("vla_prefix", "mask")  # [B, Np], True = a real token
PREFIX_KEYS = ("vla_prefix", "keys")  # [B, depth, Np, D]
PREFIX_VALUES = ("vla_prefix", "values")  # [B, depth, Np, D]
ACTION_NORM = ("flow", "x1")  # the normalized, padded chunk [B, H, model_action_dim]


class SchemaError(ValueError):
    """An observation, env, norm-stats file or checkpoint that does not fit the policy's config."""


class Normalizer(nn.Module):
    """``x_norm = (x - center) / scale`` per dim, the stats held as buffers (self-contained
    checkpoints). ``quantile``: center/scale map q01/q99 to -1/1; ``zscore``: mean/std."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.register_buffer("center", torch.zeros(width))
        self.register_buffer("scale", torch.ones(width))

    def set_stats(self, stats: Mapping, mode: str, name: str) -> None:
        width = self.center.shape[0]
        need = ("q01", "q99") if mode == "quantile" else ("mean", "std")
        values = {}
        for field in need:
            if field not in stats:
                raise SchemaError(f"norm stats {name!r} lack {field!r} (needed by {mode!r})")
            v = torch.as_tensor(stats[field], dtype=torch.float32).flatten()
            if v.shape[0] != width:
                raise SchemaError(
                    f"norm stats {name}.{field} have width {v.shape[0]}, the config expects {width}"
                )
            if not torch.isfinite(v).all():
                raise SchemaError(f"norm stats {name}.{field} are not finite: {v.tolist()}")
            values[field] = v
        if mode == "quantile":
            center = (values["q99"] + values["q01"]) / 2
            scale = (values["q99"] - values["q01"]) / 2
        else:
            center, scale = values["mean"], values["std"]
        self.center.copy_(center)
        self.scale.copy_(scale.clamp_min(1e-6))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.center) / self.scale

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.center


class FlowVLAEncoder(TensorDictModuleBase):
    """Canonical VLA keys -> prefix tokens ``("vla_prefix", "tokens")`` ``[B, Np, D]`` and mask
    ``("vla_prefix", "mask")`` ``[B, Np]``: ``tokens_per_camera`` tokens per camera, the
    instruction's words (PAD masked) and one state token, in that order. A dropped
    component (``config.drop``) has no module and no tokens; a component in :attr:`masked`
    keeps its tokens but masks them out of attention (evaluation-time ablation)."""

    def __init__(
        self, config: FlowVLAConfig, *, load_pretrained: bool = True, towers: dict | None = None
    ) -> None:
        super().__init__()
        self.config = config
        d = config.d_model
        cnn = config.backbone == "cnn"
        self.cameras = nn.ModuleDict(
            {
                cam: CameraEncoder(
                    config.image_size,
                    d,
                    width=config.encoder_width,
                    tokens=config.tokens_per_camera,
                    pooling=config.pooling,
                    film_dim=d if config.film else None,
                )
                for cam in (config.model_cameras if cnn else ())
            }
        )
        tokenizer = TaskTokenizer if config.language_mode == "task" else WordTokenizer
        self.tokenizer = tokenizer(config.vocab)
        self.language = (
            LanguageEncoder(
                len(self.tokenizer),
                d,
                max_len=config.max_instruction_len,
                layers=config.language_layers,
                heads=config.heads,
            )
            if cnn and "language" in config.components
            else None
        )
        self.vlm = None
        if not cnn:  # SigLIP + Gemma over the cameras and the instruction
            from torchrl_flowvla.components.backbones import SiglipGemmaBackbone

            self.vlm = SiglipGemmaBackbone(
                len(config.model_cameras),
                d,
                len(self.tokenizer),
                image_size=config.image_size,
                vlm=config.vlm,
                load_pretrained=load_pretrained,
                towers=towers,
            )
            if config.freeze_backbone:
                for param in self.vlm.tower_parameters():
                    param.requires_grad_(False)
        self.state = StateEncoder(config.state_dim, d) if "state" in config.components else None
        self.state_norm = Normalizer(config.state_dim)
        self.masked: frozenset[str] = frozenset()
        keys = [CAMERA_KEYS[c] for c in config.model_cameras]
        keys += [STATE_KEY] if self.state is not None else []
        keys += [INSTRUCTION_KEY] if "language" in config.components else []
        self.in_keys = keys
        self.out_keys = [PREFIX_TOKENS, PREFIX_MASK]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.vlm is not None:
            return self._forward_vlm(tensordict)
        tokens, masks = [], []
        batch = tensordict.batch_size
        language = None
        if self.language is not None:
            texts = _instructions(tensordict.get(INSTRUCTION_KEY), batch.numel())
            ids, valid = self.tokenizer.encode(texts, self.config.max_instruction_len)
            device = self.state_norm.center.device
            ids, valid = ids.to(device), valid.to(device)
            language = (self.language(ids, valid), valid & ("language" not in self.masked))
        film = None
        if self.config.film:  # the pooled instruction (zero, the identity, when masked)
            h, valid = language
            w = valid.unsqueeze(-1).to(h.dtype)
            film = (h * w).sum(1) / w.sum(1).clamp_min(1.0)
        for cam, encoder in self.cameras.items():
            t = (
                encoder(tensordict.get(CAMERA_KEYS[cam]))
                if film is None
                else encoder(tensordict.get(CAMERA_KEYS[cam]), film)
            )
            component = "wrist" if cam == "wrist_image" else "image"
            tokens.append(t)
            masks.append(torch.full(t.shape[:2], component not in self.masked, device=t.device))
        if language is not None:
            tokens.append(language[0])
            masks.append(language[1])
        return self._finish(tensordict, tokens, masks)

    def _finish(self, tensordict: TensorDictBase, tokens: list, masks: list) -> TensorDictBase:
        """Appends the state token (when the model has one) and writes the prefix."""
        if self.state is not None:
            state = self.state_norm.normalize(tensordict.get(STATE_KEY).float())
            t = self.state(state)
            tokens.append(t)
            masks.append(torch.full(t.shape[:2], "state" not in self.masked, device=t.device))
        tensordict.set(PREFIX_TOKENS, torch.cat(tokens, dim=1))
        tensordict.set(PREFIX_MASK, torch.cat(masks, dim=1))
        return tensordict

    def _forward_vlm(self, tensordict: TensorDictBase) -> TensorDictBase:
        """SigLIP + Gemma tokens (cameras, then the instruction), then the state token."""
        batch = tensordict.batch_size.numel()
        images, image_valid = [], []
        for cam in self.config.model_cameras:
            images.append(tensordict.get(CAMERA_KEYS[cam]))
            component = "wrist" if cam == "wrist_image" else "image"
            image_valid.append(component not in self.masked)
        ids = valid = None
        if "language" in self.config.components:
            texts = _instructions(tensordict.get(INSTRUCTION_KEY), batch)
            ids, valid = self.vlm.encode_text(
                texts, self.config.max_instruction_len, self.tokenizer
            )
            device = self.state_norm.center.device
            ids, valid = ids.to(device), valid.to(device) & ("language" not in self.masked)
        tokens, mask = self.vlm(images, image_valid, ids, valid)
        return self._finish(tensordict, [tokens], [mask])


def _instructions(value, n: int) -> list[str]:
    if isinstance(value, str):
        return [value] * n
    if isinstance(value, NonTensorData | NonTensorStack):
        value = value.tolist()
    if isinstance(value, str):
        return [value] * n
    texts = list(value)
    if len(texts) != n or not all(isinstance(t, str) for t in texts):
        raise SchemaError(f"language_instruction must hold {n} strings, got {value!r}")
    return texts


class CachedPrefixEncoder(TensorDictModuleBase):
    """The condition encoder followed by the head's prefix pass: writes the prefix tokens,
    mask and the cached keys/values ``("vla_prefix", "keys" | "values")``
    ``[B, depth, Np, D]``, once per query."""

    def __init__(self, encoder: FlowVLAEncoder, head: SimVLAHead) -> None:
        super().__init__()
        self.encoder, self.head = encoder, head
        self.in_keys = list(encoder.in_keys)
        self.out_keys = [PREFIX_TOKENS, PREFIX_MASK, PREFIX_KEYS, PREFIX_VALUES]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.encoder(tensordict)
        keys, values = self.head.encode_prefix(
            tensordict.get(PREFIX_TOKENS), tensordict.get(PREFIX_MASK)
        )
        tensordict.set(PREFIX_KEYS, keys)
        tensordict.set(PREFIX_VALUES, values)
        return tensordict


class VelocityModule(TensorDictModuleBase):
    """``v(x_t, t | prefix)`` ``[B, H, model_action_dim]`` (paper coordinate, ``t = 0`` noise),
    from the cached keys/values (``cached=True``) or from the whole sequence."""

    def __init__(self, head: SimVLAHead, cached: bool) -> None:
        super().__init__()
        self.head, self.cached = head, cached
        prefix = (
            [PREFIX_KEYS, PREFIX_VALUES, PREFIX_MASK] if cached else [PREFIX_TOKENS, PREFIX_MASK]
        )
        self.in_keys = [SAMPLE, FLOW_TIME, *prefix]
        self.out_keys = [VELOCITY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x_t, t = tensordict.get(SAMPLE), tensordict.get(FLOW_TIME)
        if self.cached:
            v = self.head.cached_velocity(
                x_t,
                t,
                tensordict.get(PREFIX_KEYS),
                tensordict.get(PREFIX_VALUES),
                tensordict.get(PREFIX_MASK),
            )
        else:
            v = self.head.velocity(
                x_t, t, tensordict.get(PREFIX_TOKENS), tensordict.get(PREFIX_MASK)
            )
        tensordict.set(VELOCITY, v)
        return tensordict


class FlowVLAPolicy(VLAWrapperBase):
    """A one-step-capable flow-matching VLA policy on LiberoEnv's canonical keys.

    Reads ``("observation", "image")``, ``("observation", "wrist_image")`` (where
    configured), ``("observation", "state")`` and ``language_instruction``; writes
    ``("vla_action", "chunk")`` ``[B, H, action_dim]``, unnormalized and clipped to
    ``[action_low, action_high]``. ``fs`` (Euler steps) is an attribute and a per-call
    argument; a ``generator`` or a ``("flow", "x0")`` entry (``[B, H, model_action_dim]``)
    fixes the noise, so fs=1 and fs=10 can decode from the same ``x0``. A query runs under
    ``torch.no_grad()`` in eval mode and restores the caller's train/eval mode.

    Args:
        config: a :class:`FlowVLAConfig` (or its dict form).

    Keyword Args:
        norm_stats: the demo writer's ``norm_stats.json`` (its path or content, ``{"action": {...},
            "state": {...}}``); kept as buffers.
        device: where the parameters live.
        load_pretrained: with ``backbone="siglip_gemma"`` and a ``vlm.pretrained_path``,
            read the checkpoint's weights (False: :meth:`from_checkpoint`, whose state dict
            overwrites every weight, so the pretrained checkpoint need not be present).
        towers: the backbone's tower configs from a checkpoint (:meth:`checkpoint`).
    """

    def __init__(
        self,
        config: FlowVLAConfig | Mapping,
        *,
        norm_stats: Mapping | str | Path | None = None,
        device: torch.device | str | None = None,
        load_pretrained: bool = True,
        towers: Mapping | None = None,
    ) -> None:
        config = config if isinstance(config, FlowVLAConfig) else FlowVLAConfig.from_dict(config)
        if "language" in config.components and not config.vocab:
            raise ValueError(
                "FlowVLAConfig.vocab is empty but the policy reads language: build it with "
                "FlowVLAConfig(vocab=WordTokenizer.build_vocab(instructions), ...)"
            )
        self.config = config
        super().__init__(
            action_dim=config.action_dim,
            chunk_size=config.H,
            use_state="state" in config.components,
            return_vla_action_container=False,
            wrist_image_key=CAMERA_KEYS["wrist_image"] if "wrist_image" in config.cameras else None,
        )
        self.encoder = FlowVLAEncoder(config, load_pretrained=load_pretrained, towers=towers)
        self.head = SimVLAHead(
            config.H,
            config.model_action_dim,
            d_model=config.d_model,
            depth=config.depth,
            heads=config.heads,
            mlp_dim=config.mlp_dim,
            dropout=config.dropout,
        )
        self.action_norm = Normalizer(config.action_dim)
        self.register_buffer("action_low", torch.tensor(config.action_low))
        self.register_buffer("action_high", torch.tensor(config.action_high))
        self.fs = config.fs
        self._call_fs: int | None = None
        self._call_generator: torch.Generator | None = None
        if norm_stats is not None:
            self.set_norm_stats(norm_stats)
        self._update_keys()
        if device is not None:
            self.to(device)

    # -- keys --------------------------------------------------------------------------------
    def _update_keys(self) -> None:
        super()._update_keys()
        if getattr(self, "config", None) is not None and "encoder" in self._modules:
            self.in_keys = list(self.encoder.in_keys)

    # -- modules for decoding and training ----------------------------------------------------
    def condition_encoder(self, prefix_cache: bool | None = None) -> TensorDictModuleBase:
        """Canonical keys -> prefix tokens (and, with the cache, the prefix keys/values)."""
        cache = self.config.prefix_cache if prefix_cache is None else prefix_cache
        return CachedPrefixEncoder(self.encoder, self.head) if cache else self.encoder

    def velocity_network(self, prefix_cache: bool | None = None) -> VelocityModule:
        """``(x_t, t, prefix) -> v`` ``[B, H, model_action_dim]``, paper coordinate."""
        cache = self.config.prefix_cache if prefix_cache is None else prefix_cache
        return VelocityModule(self.head, cached=cache)

    def sampler(self, prefix_cache: bool | None = None) -> EulerSampler:
        """The Euler sampler over the normalized padded chunk (``t = 0`` noise -> ``t = 1``)."""
        return EulerSampler(
            self.velocity_network(prefix_cache),
            (self.config.H, self.config.model_action_dim),
            condition_encoder=self.condition_encoder(prefix_cache),
            fs=self.fs,
            out_key=ACTION_NORM,
        )

    def loss_module(
        self, schedule: str | Mapping | TimeSampler | None = None, **kwargs
    ) -> FlowVLALoss:
        """The training loss (a :class:`FlowMatchingLoss`), on this policy's own modules."""
        return FlowVLALoss(self, self.config.schedule if schedule is None else schedule, **kwargs)

    # -- normalization -----------------------------------------------------------------------
    def set_norm_stats(self, stats: Mapping | str | Path) -> None:
        """Loads ``norm_stats.json`` content (or its path); widths must match the config."""
        if isinstance(stats, str | Path):
            import json

            stats = json.loads(Path(stats).read_text())
        for group in ("action", "state"):
            if group not in stats:
                raise SchemaError(f"norm stats lack the group {group!r}")
        mode = self.config.normalization
        self.action_norm.set_stats(stats["action"], mode, "action")
        self.encoder.state_norm.set_stats(stats["state"], mode, "state")

    def normalize_chunk(self, chunk: torch.Tensor) -> torch.Tensor:
        """Raw ``[*B, H, action_dim]`` -> normalized, zero-padded ``[*B, H, model_action_dim]``."""
        x = self.action_norm.normalize(chunk.float())
        pad = self.config.model_action_dim - self.config.action_dim
        return nn.functional.pad(x, (0, pad)) if pad else x

    def unnormalize_chunk(self, x: torch.Tensor) -> torch.Tensor:
        """Normalized ``[*B, H, model_action_dim]`` -> raw physical ``[*B, H, action_dim]``,
        clipped to the action bounds (the padded dims are dropped)."""
        raw = self.action_norm.unnormalize(x[..., : self.config.action_dim])
        return torch.minimum(torch.maximum(raw, self.action_low), self.action_high)

    # -- evaluation-time ablation -------------------------------------------------------------
    def mask_components(self, components: Iterable[str] = ()) -> FlowVLAPolicy:
        """Masks condition components out of attention at query time (the model keeps them)."""
        components = frozenset(components)
        bad = sorted(components - set(COMPONENTS))
        if bad:
            raise ValueError(f"unknown components {bad}; known: {list(COMPONENTS)}")
        absent = sorted(components - set(self.config.components))
        if absent:
            raise ValueError(
                f"cannot mask {absent}: the model has no such component "
                f"(config.components={list(self.config.components)})"
            )
        self.encoder.masked = components
        return self

    # -- checks --------------------------------------------------------------------------------
    def check_observation(self, tensordict: TensorDictBase) -> None:
        """Raises :class:`SchemaError` naming what does not fit: a missing key, an image of
        the wrong size or dtype, a state of the wrong width."""
        cfg = self.config
        for key in self.encoder.in_keys:
            if tensordict.get(key, None) is None:
                raise SchemaError(
                    f"the observation lacks {key!r}; the policy reads {self.encoder.in_keys}"
                )
        for cam in cfg.model_cameras:
            image = tensordict.get(CAMERA_KEYS[cam])
            want = (3, cfg.image_size, cfg.image_size)
            if image.dtype != torch.uint8 or tuple(image.shape[-3:]) != want:
                raise SchemaError(
                    f"{CAMERA_KEYS[cam]} is {image.dtype} {tuple(image.shape[-3:])}; the policy "
                    f"expects uint8 {want} (config.image_size={cfg.image_size})"
                )
        if self.encoder.state is not None:
            state = tensordict.get(STATE_KEY)
            if state.shape[-1] != cfg.state_dim:
                raise SchemaError(
                    f"{STATE_KEY} has width {state.shape[-1]}; config.state_dim={cfg.state_dim}"
                )

    def check_env(self, env) -> None:
        """Raises :class:`SchemaError` if ``env``'s specs do not fit the config (action width
        and bounds, cameras and image size, state width)."""
        cfg = self.config
        action = env.action_spec
        if action.shape[-1] != cfg.action_dim:
            raise SchemaError(
                f"the env's action has width {action.shape[-1]}; the policy was built for "
                f"action_dim={cfg.action_dim}"
            )
        obs = env.observation_spec
        keys = set(obs.keys(True, True))
        for cam in cfg.model_cameras:
            key = CAMERA_KEYS[cam]
            if key not in keys:
                raise SchemaError(f"the env does not emit {key!r}, which the policy reads")
            shape = tuple(obs[key].shape[-3:])
            if shape != (3, cfg.image_size, cfg.image_size):
                raise SchemaError(
                    f"the env's {key!r} is {shape}; the policy expects "
                    f"(3, {cfg.image_size}, {cfg.image_size})"
                )
        if self.encoder.state is not None:
            if STATE_KEY not in keys:
                raise SchemaError(f"the env does not emit {STATE_KEY!r}")
            if obs[STATE_KEY].shape[-1] != cfg.state_dim:
                raise SchemaError(
                    f"the env's state has width {obs[STATE_KEY].shape[-1]}; the policy expects "
                    f"state_dim={cfg.state_dim}"
                )

    # -- the query -------------------------------------------------------------------------------
    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        fs: int | None = None,
        generator: torch.Generator | None = None,
        **kwargs,
    ) -> TensorDictBase:
        """Writes ``("vla_action", "chunk")`` ``[*B, H, action_dim]`` from ``fs`` Euler steps."""
        self._call_fs = None if fs is None else check_flow_steps(fs)
        self._call_generator = generator
        try:
            return super().forward(tensordict, **kwargs)
        finally:
            self._call_fs, self._call_generator = None, None

    def _predict_chunk(self, tensordict: TensorDictBase) -> torch.Tensor:
        squeeze = tensordict.batch_dims == 0
        if squeeze:
            tensordict = tensordict.unsqueeze(0)
        if tensordict.batch_dims != 1:
            tensordict = tensordict.reshape(-1)
        self.check_observation(tensordict)
        fs = self._call_fs or check_flow_steps(self.fs)
        work = tensordict.select(*self.encoder.in_keys, NOISE, strict=False)
        device = self.action_low.device
        probe = work.get(self.encoder.in_keys[0])
        if getattr(probe, "device", device) != device:  # a CPU env's observations, a GPU policy
            work = work.to(device)
        with torch.no_grad(), _eval_mode(self):
            x = self._sampler_cached().forward(work, fs=fs, generator=self._call_generator)
            chunk = self.unnormalize_chunk(x.get(ACTION_NORM))
        return chunk.squeeze(0) if squeeze else chunk

    def _sampler_cached(self) -> EulerSampler:
        """The query's sampler, built once (kept out of ``_modules``: its modules are ours)."""
        sampler = self.__dict__.get("_sampler_instance")
        if sampler is None:
            sampler = self.__dict__["_sampler_instance"] = self.sampler()
        return sampler

    # -- checkpoints ---------------------------------------------------------------------------
    def checkpoint(self) -> dict:
        """``{"config": dict, "state_dict": ...}`` (and ``"backbone"``, the SigLIP/Gemma tower
        configs, with that backbone): loadable with ``torch.load(weights_only=True)``."""
        out = {"config": self.config.to_dict(), "state_dict": self.state_dict()}
        if self.encoder.vlm is not None:
            out["backbone"] = self.encoder.vlm.tower_configs()
        return out

    def save(self, path: str | Path) -> None:
        """Writes :meth:`checkpoint` atomically (temp file + rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.checkpoint(), tmp)
        tmp.replace(path)

    @classmethod
    def from_checkpoint(
        cls, source: str | Path | Mapping, *, expect: FlowVLAConfig | None = None, device=None
    ) -> FlowVLAPolicy:
        """Rebuilds a policy from :meth:`checkpoint` (or a saved file). Never unpickles code.
        With ``expect``, a checkpoint of another config is refused, naming the fields."""
        if isinstance(source, str | Path):
            try:
                source = torch.load(source, map_location="cpu", weights_only=True)
            except Exception as err:  # noqa: BLE001 - corrupt or unsafe
                raise SchemaError(f"cannot load the policy checkpoint {source}: {err}") from err
        if not isinstance(source, Mapping) or {"config", "state_dict"} - set(source):
            raise SchemaError("a policy checkpoint must hold 'config' and 'state_dict'")
        config = FlowVLAConfig.from_dict(source["config"])
        if expect is not None and config != expect:
            raise SchemaError(
                f"the checkpoint is of another config; differing fields (checkpoint, expected): "
                f"{config.diff(expect)}"
            )
        policy = cls(config, device=device, load_pretrained=False, towers=source.get("backbone"))
        policy.load_state_dict(source["state_dict"])
        return policy

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


@contextlib.contextmanager
def _eval_mode(module: nn.Module):
    """Puts ``module`` in eval mode for the block, then gives each submodule back its own
    mode (a frozen tower kept in eval stays in eval). A policy already in eval mode is not
    touched, so a query costs nothing more."""
    training = [m for m in module.modules() if m.training]
    if training:
        module.eval()
    try:
        yield
    finally:
        for m in training:
            m.training = True


class FlowVLALoss(FlowMatchingLoss):
    """:class:`FlowMatchingLoss` for a :class:`FlowVLAPolicy`: the raw chunk
    ``("vla_action", "chunk")`` ``[B, H, action_dim]`` is normalized and zero-padded to
    ``model_action_dim`` inside the loss; ``loss_mask`` covers the physical dims unless
    ``config.supervise_padded``; ``action_is_pad`` masks chunk steps past an episode's end."""

    @dataclass
    class _AcceptedKeys(FlowMatchingLoss._AcceptedKeys):
        target: NestedKey = ACTION_NORM
        action_chunk: NestedKey = CHUNK_KEY

    default_keys = _AcceptedKeys

    def __init__(self, policy: FlowVLAPolicy, time_sampler, **kwargs) -> None:
        cfg = policy.config
        mask = None
        if not cfg.supervise_padded and cfg.model_action_dim > cfg.action_dim:
            mask = [1.0] * cfg.action_dim + [0.0] * (cfg.model_action_dim - cfg.action_dim)
        super().__init__(
            policy.velocity_network(),
            time_sampler,
            condition_encoder=policy.condition_encoder(),
            loss_mask=mask,
            **kwargs,
        )
        self.__dict__["policy"] = policy  # not a submodule: its parameters are the network's

    @property
    def in_keys(self):
        keys = [k for k in super().in_keys if k != self.tensor_keys.target]
        return list(dict.fromkeys([self.tensor_keys.action_chunk, *keys]))

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def prepare(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = tensordict.get(self.tensor_keys.action_chunk, None)
        if chunk is None:
            raise ValueError(
                f"the batch lacks the action chunk {self.tensor_keys.action_chunk!r}; keys: "
                f"{sorted(str(k) for k in tensordict.keys(True, True))}"
            )
        cfg = self.policy.config
        if tuple(chunk.shape[-2:]) != (cfg.H, cfg.action_dim):
            raise SchemaError(
                f"the batch's chunk is {tuple(chunk.shape[-2:])}; the policy expects "
                f"(H={cfg.H}, action_dim={cfg.action_dim})"
            )
        if tensordict.batch_dims != 1:
            tensordict = tensordict.reshape(-1)
        self.policy.check_observation(tensordict)
        out = tensordict.copy()
        out.set(self.tensor_keys.target, self.policy.normalize_chunk(chunk))
        return out


def make_actor(policy: FlowVLAPolicy, replan_steps: int | None = None) -> MultiStepActorWrapper:
    """The policy as a TorchRL actor that executes ``r = replan_steps`` actions per query
    (default ``H``): ``MultiStepActorWrapper(policy, n_steps=H, replan_interval=r)``. The env
    needs :func:`actor_transforms` (``InitTracker`` and the primer of the chunk cache)."""
    H = policy.config.H
    r = H if replan_steps is None else replan_steps
    if not is_int(r) or not 1 <= r <= H:
        raise ValueError(f"replan_steps must be an integer in [1, H={H}], got {r!r}")
    return MultiStepActorWrapper(policy, n_steps=H, replan_interval=r)


def actor_transforms(policy: FlowVLAPolicy) -> Compose:
    """``InitTracker`` plus a ``TensorDictPrimer`` for the chunk cache and replan counter, as
    ``MultiStepActorWrapper`` needs them in the env's specs (a ``ParallelEnv`` included)."""
    return chunk_transforms(policy.config.H, policy.config.action_dim)


def chunk_transforms(H: int, action_dim: int) -> Compose:
    """:func:`actor_transforms` from the chunk shape alone (for env factories that must not
    hold the policy, e.g. a collector's workers)."""
    primer = TensorDictPrimer(
        Composite(
            {
                CHUNK_KEY: Unbounded((H, action_dim)),
                "counter": Unbounded((1,), dtype=torch.int32),
            }
        ),
        expand_specs=True,
    )
    return Compose(InitTracker(), primer)
