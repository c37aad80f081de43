"""Parameter counts of the paper's two SigLIP + Gemma models, built on the meta device (no
memory, no weights): the tiny model (preset ``paper_tiny``) and the full-encoder model
(preset ``paper_full``'s layer counts at PaliGemma-3B's sizes: 27 SigLIP-So400m layers,
the first 4 Gemma-2B layers of width 2048), each under the paper's 768-wide head.

    python benchmarks/backbone_params.py
"""

from __future__ import annotations

import torch

from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.envs import SUITES, suite_tasks
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
from torchrl_flowvla.policies.config import VLMConfig

HEAD = {"d_model": 768, "depth": 4, "heads": 12, "mlp_dim": 3072, "H": 10, "model_action_dim": 32}
#: PaliGemma-3B's Gemma-2B sizes, sliced to the paper's first 4 layers
GEMMA_2B = {"gemma_width": 2048, "gemma_mlp": 16384, "gemma_heads": 8, "gemma_head_dim": 256}
MODELS = {
    "paper_tiny": VLMConfig(image_size=224),
    "paper_full": VLMConfig(siglip_layers=27, gemma_layers=4, image_size=224, **GEMMA_2B),
}
#: PaliGemma's tokenizer: its word embeddings replace the WordTokenizer's when it is used
PALIGEMMA_VOCAB = 257_152


def main() -> None:
    vocab = WordTokenizer.build_vocab([t.instruction for s in SUITES for t in suite_tasks(s)])
    print("| model | total | SigLIP | Gemma | head | with PaliGemma's tokenizer |")
    print("|---|---|---|---|---|---|")
    for name, vlm in MODELS.items():
        with torch.device("meta"):
            cfg = FlowVLAConfig(backbone="siglip_gemma", vlm=vlm, vocab=vocab, action_dim=7,
                                state_dim=8, image_size=224, **HEAD)  # fmt: skip
            policy = FlowVLAPolicy(cfg)
        parts = {"vision": 0, "gemma": 0, "head": 0}
        for n, p in policy.named_parameters():
            key = next((k for k in ("vision", "gemma") if f"vlm.{k}" in n), None)
            if key is None and n.startswith("head."):
                key = "head"
            if key is not None:
                parts[key] += p.numel()
        total = sum(p.numel() for p in policy.parameters())
        words = (PALIGEMMA_VOCAB - len(vocab) - 2) * vlm.gemma_width
        print(
            f"| {name} | {total / 1e6:.2f}M | {parts['vision'] / 1e6:.2f}M | "
            f"{parts['gemma'] / 1e6:.2f}M | {parts['head'] / 1e6:.2f}M | "
            f"{(total + words) / 1e6:.2f}M |"
        )


if __name__ == "__main__":
    main()
