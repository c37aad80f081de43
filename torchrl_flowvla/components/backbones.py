"""The paper's vision-language backbone: SigLIP image tokens and a Gemma (PaliGemma) stack
over them and the instruction, giving the condition tokens of the SimVLA action head.

OpenPI's layout, built with ``transformers``: each camera's image goes through a SigLIP
vision tower (shared across cameras), a linear projector maps its patch tokens to Gemma's
width, the instruction's token embeddings follow, and the first ``gemma_layers`` Gemma
decoder layers attend over all of them bidirectionally (PaliGemma's prefix), padding masked.
A last linear layer maps Gemma's width to the action head's ``d_model``.

Without a checkpoint the towers start from random weights at the configured sizes (the
paper's tiny model: a 4-layer SigLIP slice and a 4-layer Gemma of width 512). With
``pretrained_path`` a local PaliGemma checkpoint in Hugging Face format is read (never
downloaded: ``local_files_only``), its config checked, and only the first ``siglip_layers``
and ``gemma_layers`` layers' tensors are loaded from its safetensors files (the paper's full
encoder: all 27 SigLIP layers and the first 4 PaliGemma layers). Without a tokenizer path,
the project's :class:`~torchrl_flowvla.components.encoders.WordTokenizer` is used and the
word embeddings are learned from scratch over its vocabulary.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

__all__ = ["SiglipGemmaBackbone", "BackboneError", "check_vlm_paths", "load_paligemma_slices"]


class BackboneError(ValueError):
    """A backbone checkpoint or tokenizer that cannot serve the configured backbone."""


def _transformers():
    try:
        import transformers
    except ImportError as err:  # pragma: no cover - an optional dependency
        raise ImportError(
            "the siglip_gemma backbone needs transformers: pip install -e '.[vlm]'"
        ) from err
    return transformers


def _read_paligemma_config(path: Path) -> dict:
    if not path.is_dir():
        raise BackboneError(f"pretrained_path {str(path)!r} is not a directory")
    file = path / "config.json"
    if not file.exists():
        raise BackboneError(
            f"pretrained_path {str(path)!r} holds no config.json: not a Hugging Face checkpoint"
        )
    config = json.loads(file.read_text())
    if config.get("model_type") != "paligemma":
        raise BackboneError(
            f"pretrained_path {str(path)!r} is a {config.get('model_type')!r} checkpoint; the "
            "siglip_gemma backbone loads a 'paligemma' one (vision_config + text_config)"
        )
    return config


def check_vlm_paths(vlm) -> None:
    """The cheap checks of a :class:`~torchrl_flowvla.policies.config.VLMConfig`'s local
    paths, before any work: a tokenizer directory, and a PaliGemma checkpoint directory with
    enough layers and its safetensors weights. Raises :class:`BackboneError` naming the
    value."""
    if vlm.tokenizer_path is not None and not Path(vlm.tokenizer_path).is_dir():
        raise BackboneError(f"tokenizer_path {vlm.tokenizer_path!r} is not a directory")
    if vlm.pretrained_path is None:
        return
    path = Path(vlm.pretrained_path)
    config = _read_paligemma_config(path)
    for name, want, part in (
        ("siglip_layers", vlm.siglip_layers, "vision_config"),
        ("gemma_layers", vlm.gemma_layers, "text_config"),
    ):
        have = int(config.get(part, {}).get("num_hidden_layers", 0))
        if want > have:
            raise BackboneError(
                f"vlm.{name}={want} but the checkpoint at {vlm.pretrained_path!r} has only "
                f"{have} layers"
            )
    _checkpoint_files(path)


#: where each part's tensors live in a PaliGemma checkpoint, across transformers versions
PREFIXES = {
    "vision": ("model.vision_tower.vision_model.", "vision_tower.vision_model.",
               "model.vision_tower.", "vision_tower."),
    "projector": ("model.multi_modal_projector.", "multi_modal_projector."),
    "text": ("model.language_model.", "language_model.model.", "language_model."),
}  # fmt: skip


def _checkpoint_files(path: Path) -> list[Path]:
    files = sorted(path.glob("*.safetensors"))
    if not files:
        raise BackboneError(f"pretrained_path {str(path)!r} holds no .safetensors weights")
    return files


def _part(key: str, part: str) -> str | None:
    for prefix in PREFIXES[part]:
        if key.startswith(prefix):
            return key[len(prefix) :]
    return None


def _layer_index(name: str) -> int | None:
    parts = name.split(".")
    if "layers" in parts:
        i = parts.index("layers")
        if i + 1 < len(parts) and parts[i + 1].isdigit():
            return int(parts[i + 1])
    return None


def load_paligemma_slices(
    backbone: SiglipGemmaBackbone, path: str | Path, *, load_embeddings: bool
) -> dict[str, int]:
    """Copies the first ``siglip_layers`` / ``gemma_layers`` layers (and the embeddings,
    norms and projector) of a local PaliGemma checkpoint into ``backbone``; every tensor the
    sliced towers have must be found with its shape. Returns the tensor count per part."""
    from safetensors import safe_open

    path = Path(path)
    targets = {
        "vision": (backbone.vision, backbone.siglip_layers),
        "projector": (backbone.projector, None),
        "text": (backbone.gemma, backbone.gemma_layers),
    }
    shapes = {part: module.state_dict() for part, (module, _) in targets.items()}
    found: dict[str, dict[str, torch.Tensor]] = {part: {} for part in targets}
    for file in _checkpoint_files(path):
        with safe_open(str(file), framework="pt") as f:
            for key in f.keys():
                for part, (_, n_layers) in targets.items():
                    name = _part(key, part)
                    if name is None or name not in shapes[part]:
                        continue
                    layer = _layer_index(name)
                    if n_layers is not None and layer is not None and layer >= n_layers:
                        break
                    if name == "embed_tokens.weight" and not load_embeddings:
                        break
                    tensor = f.get_tensor(key)
                    if tuple(tensor.shape) != tuple(shapes[part][name].shape):
                        raise BackboneError(
                            f"{path}: {key} has shape {tuple(tensor.shape)}, the configured "
                            f"backbone expects {tuple(shapes[part][name].shape)}"
                        )
                    found[part][name] = tensor
                    break
    loaded = {}
    for part, (module, _) in targets.items():
        expected = {
            k for k in shapes[part] if not (k == "embed_tokens.weight" and not load_embeddings)
        }
        missing = sorted(expected - set(found[part]))
        if missing:
            raise BackboneError(
                f"{path} lacks {len(missing)} tensors of the {part} part (e.g. {missing[:3]})"
            )
        module.load_state_dict(found[part], strict=False)
        loaded[part] = len(found[part])
    return loaded


class SiglipGemmaBackbone(nn.Module):
    """Camera images ``[B, 3, S, S]`` (uint8) and token ids ``[B, L]`` -> condition tokens
    ``[B, n_cameras * P + L, d_model]`` and their mask.

    Args:
        n_cameras: how many images each observation brings (they share the vision tower).
        d_model: the action head's width (the output projection's).
        vocab_size: the word vocabulary size (without a Hugging Face tokenizer).

    Keyword Args:
        image_size: the camera images' side; the vision tower runs at ``vlm.image_size``
            (resized, bilinear) when that is set, else at this size.
        vlm: a :class:`~torchrl_flowvla.policies.config.VLMConfig`.
        load_pretrained: read ``vlm.pretrained_path``'s weights (False when a checkpoint of
            this policy is about to overwrite every weight anyway).
        towers: the vision and text tower configs (:meth:`tower_configs`), as a policy
            checkpoint keeps them: the towers are built from them and ``vlm.pretrained_path``
            is not read at all (it need not exist where a trained policy is loaded).
    """

    def __init__(
        self,
        n_cameras: int,
        d_model: int,
        vocab_size: int,
        *,
        image_size: int,
        vlm,
        load_pretrained: bool = True,
        towers: dict | None = None,
    ) -> None:
        super().__init__()
        tf = _transformers()
        self.siglip_layers, self.gemma_layers = vlm.siglip_layers, vlm.gemma_layers
        self.tokenizer = None
        if vlm.tokenizer_path is not None:
            tok_path = Path(vlm.tokenizer_path)
            if not tok_path.is_dir():
                raise BackboneError(f"tokenizer_path {str(tok_path)!r} is not a directory")
            self.tokenizer = tf.AutoTokenizer.from_pretrained(str(tok_path), local_files_only=True)
            vocab_size = len(self.tokenizer)
        if towers is not None:
            vision_cfg = tf.SiglipVisionConfig(**towers["vision"])
            text_cfg = tf.GemmaConfig(**towers["text"])
            load_pretrained = False
        elif vlm.pretrained_path is not None:
            check_vlm_paths(vlm)
            config = _read_paligemma_config(Path(vlm.pretrained_path))
            vision_cfg = tf.SiglipVisionConfig(**config["vision_config"])
            text_cfg = tf.GemmaConfig(**config["text_config"])
            vision_cfg.num_hidden_layers = vlm.siglip_layers
            text_cfg.num_hidden_layers = vlm.gemma_layers
            if self.tokenizer is None:
                text_cfg.vocab_size = vocab_size
        else:
            vision_cfg = tf.SiglipVisionConfig(
                hidden_size=vlm.siglip_width,
                intermediate_size=vlm.siglip_mlp,
                num_hidden_layers=vlm.siglip_layers,
                num_attention_heads=vlm.siglip_heads,
                image_size=vlm.image_size or image_size,
                patch_size=vlm.patch_size,
            )
            text_cfg = tf.GemmaConfig(
                vocab_size=vocab_size,
                hidden_size=vlm.gemma_width,
                intermediate_size=vlm.gemma_mlp,
                num_hidden_layers=vlm.gemma_layers,
                num_attention_heads=vlm.gemma_heads,
                num_key_value_heads=vlm.gemma_kv_heads,
                head_dim=vlm.gemma_head_dim,
            )
        vision_cfg.vision_use_head = False  # the patch tokens are the condition, not a pool
        text_cfg.use_bidirectional_attention = True  # PaliGemma's prefix: full attention
        self.image_size = int(vision_cfg.image_size)
        if self.image_size % int(vision_cfg.patch_size):
            raise BackboneError(
                f"the vision tower's image size {self.image_size} is not a multiple of its "
                f"patch size {vision_cfg.patch_size}"
            )
        self.camera_size = int(image_size)
        self.n_cameras = int(n_cameras)
        self.tokens_per_image = (self.image_size // int(vision_cfg.patch_size)) ** 2
        self.vision = tf.SiglipVisionModel(vision_cfg)
        self.projector = nn.ModuleDict(
            {"linear": nn.Linear(vision_cfg.hidden_size, text_cfg.hidden_size)}
        )
        self.gemma = tf.GemmaModel(text_cfg)
        self.out = nn.Linear(text_cfg.hidden_size, d_model)
        self.vision_config, self.text_config = vision_cfg, text_cfg
        self.loaded: dict[str, int] = {}
        if vlm.pretrained_path is not None and load_pretrained:
            self.loaded = load_paligemma_slices(
                self, vlm.pretrained_path, load_embeddings=self.tokenizer is not None
            )

    def tower_configs(self) -> dict:
        """``{"vision": ..., "text": ...}``: the towers' configs as plain dicts (saved in a
        policy checkpoint, so it rebuilds without the pretrained checkpoint)."""
        return {"vision": self.vision_config.to_dict(), "text": self.text_config.to_dict()}

    def tower_parameters(self):
        """The vision tower's, the projector's and Gemma's parameters (what
        ``freeze_backbone`` freezes; the output projection stays trainable)."""
        for module in (self.vision, self.projector, self.gemma):
            yield from module.parameters()

    def encode_text(self, texts: list[str], max_len: int, fallback) -> tuple:
        """Token ids ``[B, L]`` and validity ``[B, L]``: the Hugging Face tokenizer when one
        was given, else ``fallback`` (the WordTokenizer)."""
        if self.tokenizer is None:
            return fallback.encode(texts, max_len)
        out = self.tokenizer(
            list(texts), padding="max_length", truncation=True, max_length=max_len,
            return_tensors="pt",
        )  # fmt: skip
        return out["input_ids"], out["attention_mask"].bool()

    def forward(
        self,
        images: list[torch.Tensor],
        image_valid: list[bool],
        ids: torch.Tensor | None,
        text_valid: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``images``: one uint8 ``[B, 3, S, S]`` per camera; ``image_valid``: whether each
        camera's tokens are attended (False: masked at evaluation); ``ids``/``text_valid``:
        the instruction's tokens, or None. Returns tokens ``[B, N, d_model]`` and mask."""
        parts, masks = [], []
        if images:
            x = torch.cat(images, 0)
            x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
            if x.shape[-1] != self.image_size:
                x = nn.functional.interpolate(
                    x, size=(self.image_size, self.image_size), mode="bilinear",
                    align_corners=False, antialias=True,
                )  # fmt: skip
            feats = self.vision(pixel_values=x * 2.0 - 1.0).last_hidden_state
            feats = self.projector["linear"](feats)
            batch = images[0].shape[0]
            for cam, valid in enumerate(image_valid):
                f = feats[cam * batch : (cam + 1) * batch]
                parts.append(f)
                masks.append(torch.full(f.shape[:2], bool(valid), device=f.device))
        if ids is not None:
            parts.append(self.gemma.embed_tokens(ids))
            masks.append(text_valid)
        h = torch.cat(parts, 1)
        valid = torch.cat(masks, 1)
        attend = valid.clone()
        attend[:, 0] |= ~valid.any(1)  # a row with nothing to attend keeps one slot (no NaN)
        h = self.gemma(inputs_embeds=h, attention_mask=attend.long()).last_hidden_state
        h = torch.where(valid.unsqueeze(-1), h, torch.zeros_like(h))
        return self.out(h), valid
