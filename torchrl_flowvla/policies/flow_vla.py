"""``FlowVLAPolicy``: a flow-matching VLA policy that decodes an action chunk in ``fs`` Euler steps.

Paper coordinate: ``t = 0`` is noise, ``t = 1`` is data. A query reads LiberoEnv's canonical
keys, encodes them ONCE into prefix tokens (cameras, instruction, state), caches the
prefix's keys and values in the SimVLA head, integrates ``fs`` Euler steps over the
``H`` action tokens only, and writes ``("vla_action", "chunk")`` ``[B, H, action_dim]``,
unnormalized and clipped to the env's action bounds.
"""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Iterable, Mapping
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules.vla import VLAWrapperBase

from torchrl_flowvla.components.heads import SimVLAHead
from torchrl_flowvla.components.keys import NOISE
from torchrl_flowvla.components.samplers import EulerSampler, check_flow_steps, check_noise_scale
from torchrl_flowvla.components.time_samplers import TimeSampler
from torchrl_flowvla.policies.config import CAMERA_KEYS, COMPONENTS, FlowVLAConfig
from torchrl_flowvla.policies.loss import FlowVLALoss
from torchrl_flowvla.policies.modules import (
    ACTION_NORM,
    STATE_KEY,
    CachedPrefixEncoder,
    FlowVLAEncoder,
    Normalizer,
    SchemaError,
    VelocityModule,
)

__all__ = ["FlowVLAPolicy"]


class FlowVLAPolicy(VLAWrapperBase):
    """A one-step-capable flow-matching VLA policy on LiberoEnv's canonical keys.

    Reads ``("observation", "image")``, ``("observation", "wrist_image")`` (where
    configured), ``("observation", "state")`` and ``language_instruction``; writes
    ``("vla_action", "chunk")`` ``[B, H, action_dim]``, unnormalized and clipped to
    ``[action_low, action_high]``. ``fs`` (Euler steps) is a per-call argument (its
    default ``config.fs``, read-only as :attr:`fs`); a ``generator`` or a ``("flow", "x0")`` entry (``[B, H, model_action_dim]``)
    fixes the noise, so fs=1 and fs=10 can decode from the same ``x0``; ``noise_scale`` (the
    decoding temperature: the loop starts from ``s * x0``; 1, the paper's, by default) is a
    per-call argument too. A query runs under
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
    @property
    def fs(self) -> int:
        """The default number of Euler steps of a query (``config.fs``); read-only: pass
        ``fs=`` to a call instead, so no caller's choice stays on the policy."""
        return self.config.fs

    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        fs: int | None = None,
        generator: torch.Generator | None = None,
        noise_scale: float | None = None,
        tensordict_out: TensorDictBase | None = None,
        **kwargs,
    ) -> TensorDictBase:
        """Writes ``("vla_action", "chunk")`` ``[*B, H, action_dim]`` from ``fs`` Euler steps
        (``config.fs`` when None), starting from ``noise_scale * x0`` (1 when None). Every
        choice is an argument of this call: nothing is written on the policy."""
        chunk = self.decode(tensordict, fs=fs, generator=generator, noise_scale=noise_scale)
        out = TensorDict({}, batch_size=chunk.shape[:-2], device=chunk.device)
        self._set_action(out, chunk=chunk)
        return self._output_tensordict(tensordict, out, tensordict_out)

    def _predict_chunk(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self.decode(tensordict)  # VLAWrapperBase's hook: the default query

    def decode(
        self,
        tensordict: TensorDictBase,
        *,
        fs: int | None = None,
        generator: torch.Generator | None = None,
        noise_scale: float | None = None,
    ) -> torch.Tensor:
        """The raw chunk ``[*B, H, action_dim]`` of one query (see :meth:`forward`)."""
        fs = check_flow_steps(self.config.fs if fs is None else fs)
        noise_scale = None if noise_scale is None else check_noise_scale(noise_scale)
        squeeze = tensordict.batch_dims == 0
        if squeeze:
            tensordict = tensordict.unsqueeze(0)
        if tensordict.batch_dims != 1:
            tensordict = tensordict.reshape(-1)
        self.check_observation(tensordict)
        work = tensordict.select(*self.encoder.in_keys, NOISE, strict=False)
        device = self.action_low.device
        probe = work.get(self.encoder.in_keys[0])
        if getattr(probe, "device", device) != device:  # a CPU env's observations, a GPU policy
            work = work.to(device)
        with torch.no_grad(), _eval_mode(self):
            x = self._sampler_cached().forward(
                work, fs=fs, generator=generator, noise_scale=noise_scale
            )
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
        try:
            torch.save(self.checkpoint(), tmp)
            tmp.replace(path)
        except (OSError, RuntimeError) as err:  # torch reports a full disk as a RuntimeError
            tmp.unlink(missing_ok=True)
            raise OSError(
                f"writing {path} failed ({err}): is the disk full or a file-size limit "
                "reached? The previous file, if any, is untouched"
            ) from err
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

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

    def compile_targets(self) -> list[nn.Module]:
        """The tensor-only submodules that ``torch.compile`` takes whole: each camera encoder,
        the word encoder, the state encoder and the action head (not the SigLIP + Gemma
        backbone). The tensordict plumbing around them stays eager: compiled, it guards on the
        batch's instruction strings and recompiles on every new batch. The Trainer compiles
        these in place (``nn.Module.compile``) when ``TrainerConfig.compile`` is set, so the
        state dict keeps its keys and the noise and time draws stay eager."""
        enc = self.encoder
        mods = [*enc.cameras.values(), enc.language, enc.state, self.head]
        return [m for m in mods if m is not None]


#: each policy's submodules, walked once (walking its ~100 modules costs ~55 us; a query ~4 ms)
_SUBMODULES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


@contextlib.contextmanager
def _eval_mode(module: nn.Module):
    """Puts every submodule of ``module`` in eval mode for the block, then gives each one
    back its own mode (a frozen tower kept in eval stays in eval). Only the modules in
    training mode are touched, so a query on a policy in eval mode costs nothing more."""
    modules = _SUBMODULES.get(module)
    if modules is None:
        modules = _SUBMODULES[module] = tuple(module.modules())
    training = [m for m in modules if m.training]
    for m in training:
        m.training = False
    try:
        yield
    finally:
        for m in training:
            m.training = True
