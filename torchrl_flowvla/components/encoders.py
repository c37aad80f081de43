"""Condition encoders: observations -> condition tokens ``[*B, N, D]``."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

import torch
from torch import nn

__all__ = [
    "ConvImageEncoder",
    "CameraEncoder",
    "SpatialSoftmax",
    "LanguageKeypoints",
    "FiLM",
    "WordTokenizer",
    "TaskTokenizer",
    "LanguageEncoder",
    "StateEncoder",
    "POOLINGS",
]

#: how a camera's feature map becomes tokens: average pooling to a grid, or keypoints
POOLINGS = ("avg", "spatial_softmax")


class ConvImageEncoder(nn.Module):
    """A small CNN: uint8 image ``[B, C, H, W]`` -> tokens ``[B, (H/2^n)(W/2^n), d_model]``.

    ``n_down`` stride-2 convolutions with widths ``width * 2^i`` (capped at ``4 * width``),
    then a 1x1 projection to ``d_model`` and a learned position embedding per token.
    ``width`` is the knob of the paper's encoder-scale ablation.
    """

    def __init__(
        self,
        in_channels: int,
        width: int,
        d_model: int,
        *,
        image_size: int = 128,
        n_down: int = 4,
    ) -> None:
        super().__init__()
        if width < 1 or n_down < 1:
            raise ValueError(f"width and n_down must be >= 1, got width={width}, n_down={n_down}")
        if image_size % (2**n_down):
            raise ValueError(f"image_size {image_size} is not divisible by 2^{n_down}")
        layers, c = [], in_channels
        for i in range(n_down):
            out = width * min(2**i, 4)
            layers += [nn.Conv2d(c, out, 3, stride=2, padding=1), nn.GroupNorm(1, out), nn.SiLU()]
            c = out
        self.features = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c, d_model, 1)
        side = image_size // 2**n_down
        self.pos = nn.Parameter(torch.randn(side * side, d_model) * 0.02)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = _unit_image(image, signed=False)
        tokens = self.proj(self.features(x)).flatten(2).transpose(1, 2)  # [B, N, d]
        return tokens + self.pos


def _unit_image(image: torch.Tensor, *, signed: bool) -> torch.Tensor:
    """A camera image as floats: uint8 in [0, 1] (``signed``: [-1, 1]), a float image as is.
    Under CPU autocast a uint8 image goes straight to the autocast dtype, scaled in place:
    the first convolution would cast it there anyway, and the fp32 image's four passes over
    64 x 3 x 64 x 64 floats and its cast were about 5% of a bf16 step. Every byte and every
    ``byte - 127.5`` is exact in bf16, so each pixel is rounded once: for every byte, the
    bf16 value the convolution's cast of the fp32 image gave. Elsewhere the arithmetic is
    unchanged."""
    if image.dtype != torch.uint8:
        x = image.float()
    elif image.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        x = image.to(torch.get_autocast_dtype("cpu"))
        return x.sub_(127.5).mul_(1.0 / 127.5) if signed else x.mul_(1.0 / 255.0)
    else:
        x = image.float() / 255.0
    return x * 2.0 - 1.0 if signed else x


def _groups(channels: int) -> int:
    return next(g for g in (8, 4, 2, 1) if channels % g == 0)


class FiLM(nn.Module):
    """Feature-wise linear modulation of a feature map by a condition vector:
    ``h = (1 + gamma(c)) h + beta(c)`` per channel (LIBERO's ResnetEncoder language FiLM).
    The projection starts at zero, so a new FiLM layer is the identity."""

    def __init__(self, cond_dim: int, channels: int) -> None:
        super().__init__()
        self.proj = nn.Linear(cond_dim, 2 * channels)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, h: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.proj(cond).unsqueeze(-1).unsqueeze(-1).chunk(2, dim=1)
        return (1.0 + gamma) * h + beta


class SpatialSoftmax(nn.Module):
    """Keypoint tokens from a feature map ``[B, C, h, w]`` (robomimic's spatial softmax):
    a 1x1 convolution gives ``keypoints`` attention maps, each softmaxed over the positions;
    keypoint ``k`` is its expected ``(x, y)`` in ``[-1, 1]`` and the features it attends to,
    ``[B, keypoints, C + 2]``."""

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        if keypoints < 1:
            raise ValueError(f"keypoints must be >= 1, got {keypoints}")
        self.logits = nn.Conv2d(channels, keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        attn = self.logits(x).flatten(2).softmax(-1)  # [B, K, hw]
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, h, device=x.device, dtype=attn.dtype),
            torch.linspace(-1, 1, w, device=x.device, dtype=attn.dtype),
            indexing="ij",
        )
        grid = torch.stack([xs.flatten(), ys.flatten()], -1)  # [hw, 2]
        coords = attn @ grid  # [B, K, 2]
        feats = attn @ x.flatten(2).transpose(1, 2).to(attn.dtype)  # [B, K, C]
        return torch.cat([feats, coords], -1)


class LanguageKeypoints(nn.Module):
    """Keypoints that an instruction chooses: ``keypoints`` queries from a condition vector
    ``[B, query_dim]`` attend over a feature map ``[B, C, h, w]`` (dot products with a 1x1
    key projection, softmaxed over the positions); each keypoint is its expected ``(x, y)``
    in ``[-1, 1]`` and the features it attends to, ``[B, keypoints, C + 2]``. Spatial
    softmax whose attention maps the instruction picks: "where is the red block" becomes
    two coordinates the action head can read."""

    def __init__(self, channels: int, query_dim: int, keypoints: int, key_dim: int = 32):
        super().__init__()
        if keypoints < 1 or key_dim < 1:
            raise ValueError(f"keypoints and key_dim must be >= 1, got {keypoints}, {key_dim}")
        self.keypoints, self.key_dim = int(keypoints), int(key_dim)
        self.keys = nn.Conv2d(channels, key_dim, 1)
        self.queries = nn.Linear(query_dim, keypoints * key_dim)

    def forward(self, x: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        keys = self.keys(x).flatten(2)  # [B, d_k, hw]
        q = self.queries(query).view(b, self.keypoints, self.key_dim)
        attn = (q @ keys / math.sqrt(self.key_dim)).softmax(-1)  # [B, K, hw]
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, h, device=x.device, dtype=attn.dtype),
            torch.linspace(-1, 1, w, device=x.device, dtype=attn.dtype),
            indexing="ij",
        )
        grid = torch.stack([xs.flatten(), ys.flatten()], -1)  # [hw, 2]
        feats = attn @ x.flatten(2).transpose(1, 2).to(attn.dtype)  # [B, K, C]
        return torch.cat([feats, attn @ grid], -1)


class CameraEncoder(nn.Module):
    """One camera: uint8 image ``[B, 3, S, S]`` -> ``tokens`` condition tokens ``[B, N, D]``.

    Stride-2 convolutions with GroupNorm and SiLU (widths ``width, 2 width, 2 width, ...``)
    until the feature map is ``sqrt(tokens)`` on a side (then adaptive average pooling to
    exactly that grid), a linear projection to ``d_model`` and a learned position
    embedding. No torchvision.

    Keyword Args:
        pooling: ``"avg"`` (the grid above) or ``"spatial_softmax"``: the convolutions stop
            at an 8x8 map (or the token grid, if larger) and :class:`SpatialSoftmax` gives
            ``tokens`` keypoint tokens.
        film_dim: when set, a :class:`FiLM` layer after each stage modulates the feature
            map by the condition vector passed to :meth:`forward` (``film=``), ``[B, film_dim]``.
        keypoints, query_dim: when ``keypoints > 0``, :class:`LanguageKeypoints` over the
            feature map of the last stage at least 8 pixels on a side (or the first stage)
            add ``keypoints`` tokens, chosen by the condition vector passed as ``query=``
            ``[B, query_dim]``: ``[B, tokens + keypoints, D]``.
    """

    def __init__(
        self,
        image_size: int,
        d_model: int,
        *,
        width: int = 16,
        tokens: int = 16,
        pooling: str = "avg",
        film_dim: int | None = None,
        keypoints: int = 0,
        query_dim: int | None = None,
    ):
        super().__init__()
        if keypoints and query_dim is None:
            raise ValueError(f"keypoints={keypoints} needs query_dim (the condition's width)")
        side = math.isqrt(tokens)
        if tokens < 1 or side * side != tokens:
            raise ValueError(f"tokens must be a perfect square >= 1, got tokens={tokens}")
        if width < 1 or d_model < 1:
            raise ValueError(f"width and d_model must be >= 1, got {width}, {d_model}")
        if image_size < side:
            raise ValueError(f"image_size {image_size} is smaller than the token grid {side}")
        if pooling not in POOLINGS:
            raise ValueError(f"pooling must be one of {POOLINGS}, got {pooling!r}")
        stop = side if pooling == "avg" else max(side, min(8, image_size))
        layers, c, size, widths, sizes = [], 3, image_size, [], []
        while size // 2 >= stop and len(layers) < 5 * 3:
            out = width * (1 if not layers else 2)
            layers += [nn.Conv2d(c, out, 3, stride=2, padding=1), nn.GroupNorm(_groups(out), out)]
            layers.append(nn.SiLU())
            c, size = out, (size + 1) // 2
            widths.append(out)
            sizes.append(size)
        self.features = nn.Sequential(*layers) if layers else nn.Identity()
        self.pooling = pooling
        if pooling == "avg":
            self.pool = nn.AdaptiveAvgPool2d(side)
            self.proj = nn.Linear(c, d_model)
        else:
            self.pool = SpatialSoftmax(c, tokens)
            self.proj = nn.Linear(c + 2, d_model)
        self.pos = nn.Parameter(torch.randn(tokens, d_model) * 0.02)
        self.film = None if film_dim is None else nn.ModuleList(FiLM(film_dim, w) for w in widths)
        self.keypoints = None
        if keypoints:
            fine = [i for i, n in enumerate(sizes) if n >= min(8, image_size)]
            self.tap = fine[-1] if fine else 0  # the stage whose map the keypoints read
            tap_width = widths[self.tap] if widths else 3
            self.keypoints = LanguageKeypoints(tap_width, query_dim, keypoints)
            self.keypoint_proj = nn.Linear(tap_width + 2, d_model)
            self.keypoint_pos = nn.Parameter(torch.randn(keypoints, d_model) * 0.02)

    def forward(
        self,
        image: torch.Tensor,
        film: torch.Tensor | None = None,
        query: torch.Tensor | None = None,
    ) -> torch.Tensor:
        x = _unit_image(image, signed=True)
        if self.keypoints is not None and query is None:
            raise ValueError("this CameraEncoder has language keypoints: pass query=[B, dim]")
        tapped = None
        if self.film is None and self.keypoints is None:
            x = self.features(x)
        else:
            if self.film is not None and film is None:
                raise ValueError("this CameraEncoder has FiLM layers: pass film=[B, film_dim]")
            if self.keypoints is not None and not len(self.features):
                tapped = x  # no stage: the keypoints read the image itself
            for stage in range(len(self.features) // 3):
                x = self.features[3 * stage : 3 * stage + 3](x)
                if self.film is not None:
                    x = self.film[stage](x, film)
                if self.keypoints is not None and stage == self.tap:
                    tapped = x
        if self.pooling == "avg":
            x = self.pool(x).flatten(2).transpose(1, 2)  # [B, side * side, C]
        else:
            x = self.pool(x)  # [B, tokens, C + 2]
        tokens = self.proj(x) + self.pos
        if self.keypoints is None:
            return tokens
        points = self.keypoint_proj(self.keypoints(tapped, query)) + self.keypoint_pos
        return torch.cat([tokens, points.to(tokens.dtype)], dim=1)


class WordTokenizer:
    """Word-level tokenizer built from the training instructions.

    Lower-cases, splits punctuation off words; ids ``0`` = PAD, ``1`` = UNK (an unknown word
    never crashes), then the vocabulary in order. ``encode`` returns ids ``[B, L]`` and a
    validity mask ``[B, L]`` (True = a real token).
    """

    PAD, UNK = 0, 1
    _pattern = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")

    def __init__(self, vocab: Sequence[str]):
        vocab = list(vocab)
        if len(set(vocab)) != len(vocab):
            raise ValueError("vocab holds duplicate words")
        self.vocab = vocab
        self.index = {w: i + 2 for i, w in enumerate(vocab)}

    @classmethod
    def split(cls, text: str) -> list[str]:
        return cls._pattern.findall(str(text).lower())

    @classmethod
    def build_vocab(cls, instructions: Sequence[str]) -> tuple[str, ...]:
        """The sorted set of words in ``instructions``."""
        return tuple(sorted({w for text in instructions for w in cls.split(text)}))

    def __len__(self) -> int:
        return len(self.vocab) + 2

    def encode(self, texts: Sequence[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        ids = torch.zeros(len(texts), max_len, dtype=torch.long)
        for row, text in enumerate(texts):
            words = [self.index.get(w, self.UNK) for w in self.split(text)][:max_len]
            ids[row, : len(words)] = torch.tensor(words, dtype=torch.long)
        return ids, ids != self.PAD


class TaskTokenizer(WordTokenizer):
    """One token per whole instruction: each distinct instruction of the vocabulary is its
    own id, so the language encoder holds a task embedding (the grounding diagnostic). The
    same interface as :class:`WordTokenizer`; an instruction it does not know is UNK."""

    def __init__(self, vocab: Sequence[str]):
        super().__init__(vocab)

    @classmethod
    def build_vocab(cls, instructions: Sequence[str]) -> tuple[str, ...]:
        """The sorted set of whole instructions."""
        return tuple(sorted({str(t) for t in instructions}))

    def encode(self, texts: Sequence[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        ids = torch.tensor([[self.index.get(str(t), self.UNK)] for t in texts], dtype=torch.long)
        ids = ids.reshape(len(texts), 1)
        return ids, ids != self.PAD


class LanguageEncoder(nn.Module):
    """Token ids ``[B, L]`` and mask ``[B, L]`` -> language tokens ``[B, L, D]``: a learned
    embedding plus position, then ``layers`` (0-2) pre-LN transformer layers that ignore PAD."""

    def __init__(
        self, vocab_size: int, d_model: int, *, max_len: int, layers: int = 1, heads: int = 4
    ):
        super().__init__()
        self.embed = nn.Embedding(vocab_size, d_model, padding_idx=WordTokenizer.PAD)
        self.pos = nn.Parameter(torch.randn(max_len, d_model) * 0.02)
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                d_model, heads, 4 * d_model, 0.0, batch_first=True, norm_first=True
            )
            for _ in range(layers)
        )

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.embed(ids) + self.pos[: ids.shape[1]]
        pad = ~mask
        safe = pad.clone()
        safe[:, 0] = False  # an empty instruction still attends to one slot (no NaN rows)
        if self.layers and h.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            # CPU flash attention's bf16 backward is about 9x its fp32 one (as in the action
            # head's blocks): under CPU autocast these few-token layers run in fp32
            with torch.autocast("cpu", enabled=False):
                h = h.float()
                for layer in self.layers:
                    h = layer(h, src_key_padding_mask=safe)
            return h
        for layer in self.layers:
            h = layer(h, src_key_padding_mask=safe)
        return h


class StateEncoder(nn.Module):
    """Normalized proprioception ``[B, state_dim]`` -> one token ``[B, 1, D]``."""

    def __init__(self, state_dim: int, d_model: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim, d_model), nn.SiLU(), nn.Linear(d_model, d_model)
        )

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state.float()).unsqueeze(-2)
