"""The pieces of a :class:`~torchrl_flowvla.policies.FlowVLAPolicy`: its TensorDict keys, the
action normalizer, the condition encoder (cameras, instruction, state -> prefix tokens),
the cached-prefix encoder and the velocity module."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_flowvla.components.encoders import (
    CameraEncoder,
    LanguageEncoder,
    StateEncoder,
    TaskTokenizer,
    WordTokenizer,
)
from torchrl_flowvla.components.heads import SimVLAHead
from torchrl_flowvla.components.keys import FLOW_TIME, SAMPLE, VELOCITY
from torchrl_flowvla.policies.config import CAMERA_KEYS, FlowVLAConfig

__all__ = [
    "ACTION_NORM",
    "CHUNK_KEY",
    "INSTRUCTION_KEY",
    "PREFIX_KEYS",
    "PREFIX_MASK",
    "PREFIX_TOKENS",
    "PREFIX_VALUES",
    "STATE_KEY",
    "CachedPrefixEncoder",
    "FlowVLAEncoder",
    "Normalizer",
    "SchemaError",
    "VelocityModule",
]

STATE_KEY = ("observation", "state")
INSTRUCTION_KEY = "language_instruction"
CHUNK_KEY = ("vla_action", "chunk")
PREFIX_TOKENS = ("vla_prefix", "tokens")  # [B, Np, D]
PREFIX_MASK = ("vla_prefix", "mask")  # [B, Np], True = a real token
PREFIX_KEYS = ("vla_prefix", "keys")  # [B, depth, Np, D]
PREFIX_VALUES = ("vla_prefix", "values")  # [B, depth, Np, D]
#: the auxiliary head's estimate of the named object's table position [B, 2] (scaled by
#: TARGET_XY_SCALE), and its label in a training batch (metres)
AUX_TARGET = ("vla_prefix", "target_xy")
TARGET_XY = ("privileged", "target_xy")
TARGET_XY_SCALE = 0.25  # the tabletop's objects lie within +-0.22 x +-0.29 m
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
    ``("vla_prefix", "mask")`` ``[B, Np]``: ``tokens_per_camera`` tokens per camera (plus
    its ``language_keypoints``), the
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
                    keypoints=config.language_keypoints,
                    query_dim=d if config.language_keypoints else None,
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
        self.aux_target = None  # created last: every other parameter initializes as without it
        if config.aux_target_weight > 0:
            self.aux_target = nn.Linear(d, 2)
            self.out_keys = [*self.out_keys, AUX_TARGET]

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
        pooled = None
        if self.config.film or self.config.language_keypoints:
            h, valid = language  # the pooled instruction (zero, the identity, when masked)
            w = valid.unsqueeze(-1).to(h.dtype)
            pooled = (h * w).sum(1) / w.sum(1).clamp_min(1.0)
        film = pooled if self.config.film else None
        query = pooled if self.config.language_keypoints else None
        for cam, encoder in self.cameras.items():
            image = tensordict.get(CAMERA_KEYS[cam])
            if film is None and query is None:
                t = encoder(image)  # the call before the levers, unchanged
            else:
                t = encoder(image, film, query)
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
        if self.aux_target is not None:  # the first camera's first language keypoint token
            first = tokens[0][:, self.config.tokens_per_camera]
            tensordict.set(AUX_TARGET, self.aux_target(first))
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
