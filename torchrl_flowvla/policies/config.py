"""``FlowVLAConfig``: every knob of a :class:`~torchrl_flowvla.policies.FlowVLAPolicy`.

Checked in ``__post_init__`` (each error names the field), saved inside every checkpoint,
and round-tripped through plain dicts (``to_dict`` / ``from_dict``), so Hydra configs work.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any

from torchrl_flowvla._checks import is_int, is_real
from torchrl_flowvla._fields import DictFields
from torchrl_flowvla.components.encoders import POOLINGS
from torchrl_flowvla.components.time_samplers import schedule_spec

__all__ = [
    "FlowVLAConfig",
    "VLMConfig",
    "CAMERA_KEYS",
    "COMPONENTS",
    "NORMALIZATIONS",
    "LANGUAGE_MODES",
    "BACKBONES",
]

#: camera name -> canonical observation key (LiberoEnv's schema)
CAMERA_KEYS = {"image": ("observation", "image"), "wrist_image": ("observation", "wrist_image")}
#: condition components that ``drop`` (train without) and ``mask`` (evaluate without) accept
COMPONENTS = ("image", "wrist", "language", "state")
#: component of each camera, for ``drop``
CAMERA_COMPONENT = {"image": "image", "wrist_image": "wrist"}
NORMALIZATIONS = ("quantile", "zscore")
#: how an instruction is tokenized: its words, or one token per whole instruction (a task id)
LANGUAGE_MODES = ("words", "task")
#: the fields added after the first checkpoints, with their off values: a run key leaves a
#: field out while it is off, so every earlier run keeps its key
LEVER_DEFAULTS = {
    "pooling": "avg",
    "film": False,
    "language_mode": "words",
    "backbone": "cnn",
    "vlm": None,
    "freeze_backbone": False,
    "language_keypoints": 0,
    "aux_target_weight": 0.0,
}
#: the condition encoders: our small CNNs and word embeddings, or SigLIP + Gemma
BACKBONES = ("cnn", "siglip_gemma")


@dataclasses.dataclass(frozen=True)
class VLMConfig:
    """The ``siglip_gemma`` backbone's sizes (the paper's tiny model by default: a 4-layer
    SigLIP-So400m slice and a 4-layer Gemma of width 512, 8 heads, one KV head of width 64).

    Attributes:
        siglip_layers, siglip_width, siglip_heads, siglip_mlp, patch_size: the vision tower
            (So400m: width 1152, 16 heads, mlp 4304, patch 14).
        image_size: the side the vision tower runs at (the cameras are resized to it); None:
            the cameras' own size.
        gemma_layers, gemma_width, gemma_mlp, gemma_heads, gemma_kv_heads, gemma_head_dim:
            the Gemma stack.
        pretrained_path: a local PaliGemma checkpoint directory (Hugging Face format); its
            config sets the sizes above (but the layer counts, which slice it) and its first
            layers' weights are loaded. None: random initialization.
        tokenizer_path: a local Hugging Face tokenizer directory; None: the project's
            WordTokenizer over ``FlowVLAConfig.vocab``.
    """

    siglip_layers: int = 4
    siglip_width: int = 1152
    siglip_heads: int = 16
    siglip_mlp: int = 4304
    patch_size: int = 14
    image_size: int | None = None
    gemma_layers: int = 4
    gemma_width: int = 512
    gemma_mlp: int = 2048
    gemma_heads: int = 8
    gemma_kv_heads: int = 1
    gemma_head_dim: int = 64
    pretrained_path: str | None = None
    tokenizer_path: str | None = None

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in ("pretrained_path", "tokenizer_path"):
                if value is not None and not isinstance(value, str):
                    raise TypeError(
                        f"VLMConfig.{f.name} must be a path string or None, got {value!r}"
                    )
                continue
            if f.name == "image_size" and value is None:
                continue
            if not is_int(value) or value < 1:
                raise ValueError(
                    f"VLMConfig.{f.name} must be an integer >= 1, got {f.name}={value!r}"
                )
        if self.siglip_width % self.siglip_heads:
            raise ValueError(
                f"VLMConfig.siglip_width ({self.siglip_width}) must be divisible by "
                f"siglip_heads ({self.siglip_heads})"
            )
        if self.gemma_heads % self.gemma_kv_heads:
            raise ValueError(
                f"VLMConfig.gemma_heads ({self.gemma_heads}) must be a multiple of "
                f"gemma_kv_heads ({self.gemma_kv_heads})"
            )


def _int(name: str, value: Any, low: int) -> int:
    if not is_int(value) or value < low:
        raise ValueError(f"FlowVLAConfig.{name} must be an integer >= {low}, got {name}={value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class FlowVLAConfig(DictFields):
    """The policy's configuration. Paper coordinate for the schedule (``t = 0`` noise).

    Attributes:
        H: chunk length (actions predicted per query).
        action_dim: the env's physical action width (4 for the tabletop, 7 for LIBERO).
        model_action_dim: the padded width the head works in (32, as OpenPI); padded dims
            are zero in the normalized space and dropped on output.
        supervise_padded: False = loss on the physical dims only (the paper's "Mask"
            recipe); True = on all ``model_action_dim`` dims ("Full32").
        state_dim: proprioception width.
        cameras: which cameras to read (``"image"``, ``"wrist_image"``).
        image_size: square image side S the cameras deliver.
        encoder_width: CNN width per camera; tokens_per_camera: its token budget (a square).
        language_layers: transformer layers over the word embeddings (0-2);
            max_instruction_len: words kept per instruction.
        d_model, depth, heads, mlp_dim, dropout: the action head.
        schedule: training time schedule spec (``"shift(4)"``, ``"uniform"``, ...).
        fs: default number of Euler steps per query.
        normalization: ``"quantile"`` (q01/q99 -> [-1, 1], OpenPI pi05) or ``"zscore"``.
        drop: condition components left out of the model (``image``, ``wrist``,
            ``language``, ``state``): they contribute no tokens at all.
        vocab: the word vocabulary (built from the training instructions).
        action_low, action_high: the env's action bounds; outputs are clipped to them.
        prefix_cache: decode with the cached prefix (True) or rerun it every step.
        pooling: how a camera's feature map becomes its tokens: ``"avg"`` (a grid of
            average-pooled cells) or ``"spatial_softmax"`` (robomimic's keypoints).
        film: the pooled instruction modulates every CNN stage's feature map
            (``h = (1 + gamma) h + beta``, identity at init; LIBERO's ResnetEncoder style).
        language_mode: ``"words"`` (the instruction's words) or ``"task"``: one token per
            whole instruction, so the language encoder holds a task embedding (the grounding
            diagnostic: a control failure stays, a grounding failure goes away).
        backbone: ``"cnn"`` (our camera CNNs and word embeddings) or ``"siglip_gemma"``
            (the paper's SigLIP + Gemma stack, sized by ``vlm``).
        vlm: a :class:`VLMConfig` (or its dict) for ``backbone="siglip_gemma"``; None there
            means the paper's tiny sizes.
        freeze_backbone: the SigLIP, projector and Gemma weights are not trained.
        language_keypoints: when > 0, each camera adds this many tokens chosen by the
            instruction (:class:`~torchrl_flowvla.components.encoders.LanguageKeypoints`:
            the pooled instruction's queries attend over the camera's 8x8 feature map; each
            token carries the expected ``(x, y)`` it attends to), a localization lever for
            "the named object"; 0 (default) adds none.
    """

    LIST_FIELDS = ("cameras", "drop", "vocab")  # to_dict's lists (not a field)

    H: int = 10
    action_dim: int = 4
    model_action_dim: int = 32
    supervise_padded: bool = False
    state_dim: int = 8
    cameras: tuple[str, ...] = ("image", "wrist_image")
    image_size: int = 64
    encoder_width: int = 16
    tokens_per_camera: int = 16
    language_layers: int = 1
    max_instruction_len: int = 24
    d_model: int = 64
    depth: int = 3
    heads: int = 4
    mlp_dim: int = 256
    dropout: float = 0.0
    schedule: str = "shift(4)"
    fs: int = 1
    normalization: str = "quantile"
    drop: tuple[str, ...] = ()
    vocab: tuple[str, ...] = ()
    action_low: float = -1.0
    action_high: float = 1.0
    prefix_cache: bool = True
    pooling: str = "avg"
    film: bool = False
    language_mode: str = "words"
    backbone: str = "cnn"
    vlm: VLMConfig | None = None
    freeze_backbone: bool = False
    language_keypoints: int = 0
    aux_target_weight: float = 0.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name, low in (
            ("H", 1),
            ("action_dim", 1),
            ("model_action_dim", 1),
            ("state_dim", 1),
            ("image_size", 8),
            ("encoder_width", 1),
            ("tokens_per_camera", 1),
            ("language_layers", 0),
            ("max_instruction_len", 1),
            ("d_model", 2),
            ("depth", 1),
            ("heads", 1),
            ("mlp_dim", 1),
            ("fs", 1),
        ):
            set_(self, name, _int(name, getattr(self, name), low))
        if self.model_action_dim < self.action_dim:
            raise ValueError(
                f"FlowVLAConfig.model_action_dim ({self.model_action_dim}) must be >= "
                f"action_dim ({self.action_dim})"
            )
        if self.language_layers > 2:
            raise ValueError(
                f"FlowVLAConfig.language_layers must be 0, 1 or 2, got {self.language_layers}"
            )
        if self.d_model % self.heads or (self.d_model // self.heads) % 2:
            raise ValueError(
                f"FlowVLAConfig.d_model ({self.d_model}) must be divisible by heads "
                f"({self.heads}) with an even width per head"
            )
        side = math.isqrt(self.tokens_per_camera)
        if side * side != self.tokens_per_camera:
            raise ValueError(
                "FlowVLAConfig.tokens_per_camera must be a perfect square, got "
                f"{self.tokens_per_camera}"
            )
        for name in ("cameras", "drop", "vocab"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, Sequence):
                raise TypeError(f"FlowVLAConfig.{name} must be a list of strings, got {value!r}")
            set_(self, name, tuple(str(v) for v in value))
        unknown = [c for c in self.cameras if c not in CAMERA_KEYS]
        if unknown or not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(
                f"FlowVLAConfig.cameras must be distinct names from {sorted(CAMERA_KEYS)}, "
                f"got {list(self.cameras)}"
            )
        bad = [c for c in self.drop if c not in COMPONENTS]
        if bad:
            raise ValueError(
                f"FlowVLAConfig.drop names unknown components {bad}; known: {list(COMPONENTS)}"
            )
        if not self.components:
            raise ValueError(f"FlowVLAConfig.drop={list(self.drop)} leaves no condition component")
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(
                f"FlowVLAConfig.normalization must be one of {NORMALIZATIONS}, got "
                f"{self.normalization!r}"
            )
        if not isinstance(self.dropout, numbers.Real) or not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"FlowVLAConfig.dropout must be in [0, 1), got {self.dropout!r}")
        try:
            set_(self, "schedule", schedule_spec(self.schedule))
        except (TypeError, ValueError) as err:
            raise ValueError(f"FlowVLAConfig.schedule={self.schedule!r}: {err}") from None
        if not float(self.action_low) < float(self.action_high):
            raise ValueError(
                f"FlowVLAConfig.action_low ({self.action_low}) must be < action_high "
                f"({self.action_high})"
            )
        set_(self, "action_low", float(self.action_low))
        set_(self, "action_high", float(self.action_high))
        for name, choices in (("pooling", POOLINGS), ("language_mode", LANGUAGE_MODES)):
            if getattr(self, name) not in choices:
                raise ValueError(
                    f"FlowVLAConfig.{name} must be one of {choices}, got {getattr(self, name)!r}"
                )
        set_(self, "language_keypoints", _int("language_keypoints", self.language_keypoints, 0))
        if self.language_keypoints and "language" not in self.components:
            raise ValueError(
                f"FlowVLAConfig.language_keypoints={self.language_keypoints} needs the language "
                f"component, but drop={list(self.drop)}"
            )
        w = self.aux_target_weight
        if not is_real(w) or not 0.0 <= w < math.inf:
            raise ValueError(
                f"FlowVLAConfig.aux_target_weight must be a finite number >= 0, got {w!r}"
            )
        set_(self, "aux_target_weight", float(w))
        if w > 0 and self.language_keypoints < 1:
            raise ValueError(
                f"FlowVLAConfig.aux_target_weight={w} supervises the first language keypoint: "
                "set language_keypoints >= 1"
            )
        if self.film is True and "language" not in self.components:
            raise ValueError(
                f"FlowVLAConfig.film=True needs the language component, but drop={list(self.drop)}"
            )
        if self.backbone not in BACKBONES:
            raise ValueError(
                f"FlowVLAConfig.backbone must be one of {BACKBONES}, got {self.backbone!r}"
            )
        if self.backbone == "siglip_gemma":
            vlm = self.vlm
            if vlm is None:
                vlm = VLMConfig()
            elif isinstance(vlm, Mapping):
                unknown = sorted(set(vlm) - {f.name for f in dataclasses.fields(VLMConfig)})
                if unknown:
                    raise ValueError(f"FlowVLAConfig.vlm got unknown fields {unknown}")
                vlm = VLMConfig(**vlm)
            elif not isinstance(vlm, VLMConfig):
                raise TypeError(f"FlowVLAConfig.vlm must be a VLMConfig or a dict, got {vlm!r}")
            set_(self, "vlm", vlm)
            for name, off in (
                ("film", False),
                ("pooling", "avg"),
                ("language_mode", "words"),
                ("language_keypoints", 0),
            ):
                if getattr(self, name) != off:
                    raise ValueError(
                        f"FlowVLAConfig.{name}={getattr(self, name)!r} is a lever of the cnn "
                        "backbone; backbone='siglip_gemma' has its own encoders"
                    )
        elif self.vlm is not None or self.freeze_backbone is not False:
            raise ValueError(
                "FlowVLAConfig.vlm and freeze_backbone apply to backbone='siglip_gemma', "
                f"not {self.backbone!r}"
            )
        for name in ("supervise_padded", "prefix_cache", "film", "freeze_backbone"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"FlowVLAConfig.{name} must be a bool, got {getattr(self, name)!r}")

    # -- derived ---------------------------------------------------------------------------
    @property
    def components(self) -> tuple[str, ...]:
        """The condition components the model has (``COMPONENTS`` minus ``drop``)."""
        have = [CAMERA_COMPONENT[c] for c in self.cameras] + ["language", "state"]
        return tuple(c for c in COMPONENTS if c in have and c not in self.drop)

    @property
    def model_cameras(self) -> tuple[str, ...]:
        """The cameras the model encodes (``cameras`` minus dropped ones)."""
        return tuple(c for c in self.cameras if CAMERA_COMPONENT[c] not in self.drop)

    # -- dict round trip -------------------------------------------------------------------
    def replace(self, **changes) -> FlowVLAConfig:
        return dataclasses.replace(self, **changes)

    def diff(self, other: FlowVLAConfig) -> dict[str, tuple[Any, Any]]:
        """Fields whose values differ: ``{name: (self's, other's)}``."""
        a, b = self.to_dict(), other.to_dict()
        return {k: (a[k], b[k]) for k in a if a[k] != b[k]}
