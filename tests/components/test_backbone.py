"""The SigLIP + Gemma backbone (issue 22): a tiny PaliGemma built with transformers, saved
with save_pretrained and loaded through our path (sliced to its first layers), decoding at
fs=1 and fs=10 with and without the prefix cache, a weights_only checkpoint round trip,
freezing, and the clear errors for a wrong path, another architecture and too many layers."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import NonTensorStack, TensorDict

transformers = pytest.importorskip("transformers")

from torchrl_flowvla.components.backbones import BackboneError  # noqa: E402
from torchrl_flowvla.components.encoders import WordTokenizer  # noqa: E402
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy  # noqa: E402

TEXTS = ["put the red block on the plate", "lift the blue block"]
VOCAB = WordTokenizer.build_vocab(TEXTS)
TINY = dict(siglip_layers=2, siglip_width=32, siglip_heads=2, siglip_mlp=64, patch_size=8,
            gemma_layers=2, gemma_width=32, gemma_mlp=64, gemma_heads=2, gemma_kv_heads=1,
            gemma_head_dim=16)  # fmt: skip
HEAD = dict(d_model=32, depth=2, heads=2, mlp_dim=64, H=4)


@pytest.fixture(scope="module")
def paligemma_dir(tmp_path_factory):
    """A tiny PaliGemma (2 SigLIP layers, 2 Gemma layers, width 32) in Hugging Face format."""
    path = tmp_path_factory.mktemp("paligemma")
    torch.manual_seed(0)
    vision = transformers.SiglipVisionConfig(
        hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
        image_size=32, patch_size=8,
    )  # fmt: skip
    text = transformers.GemmaConfig(
        vocab_size=64, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
        num_attention_heads=2, num_key_value_heads=1, head_dim=16,
    )  # fmt: skip
    config = transformers.PaliGemmaConfig(
        vision_config=vision.to_dict(), text_config=text.to_dict(), projection_dim=32
    )
    model = transformers.PaliGemmaForConditionalGeneration(config)
    model.save_pretrained(path)
    return path, {k: v.clone() for k, v in model.state_dict().items()}


def obs(B=2, S=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    img = lambda: torch.randint(0, 256, (B, 3, S, S), dtype=torch.uint8, generator=g)  # noqa: E731
    return TensorDict(
        {
            "observation": {"image": img(), "wrist_image": img(),
                            "state": torch.randn(B, 8, generator=g)},
            "language_instruction": NonTensorStack(*TEXTS[:B]),
        },
        [B],
    )  # fmt: skip


def tiny_policy(seed=0, **vlm):
    torch.manual_seed(seed)
    cfg = FlowVLAConfig(backbone="siglip_gemma", vlm={**TINY, **vlm}, vocab=VOCAB, **HEAD)
    return FlowVLAPolicy(cfg)


def _saved(state, suffix):
    (value,) = [v for k, v in state.items() if k.endswith(suffix)]
    return value


def test_a_saved_paligemma_loads_sliced_to_its_first_layers(paligemma_dir):
    path, saved = paligemma_dir
    p = tiny_policy(pretrained_path=str(path), siglip_layers=1, gemma_layers=1)
    vlm = p.encoder.vlm
    assert len(vlm.vision.encoder.layers) == 1 and len(vlm.gemma.layers) == 1
    assert vlm.loaded["vision"] > 0 and vlm.loaded["text"] > 0 and vlm.loaded["projector"] == 2
    ours = vlm.vision.encoder.layers[0].self_attn.q_proj.weight
    assert torch.equal(ours, _saved(saved, "encoder.layers.0.self_attn.q_proj.weight"))
    ours = vlm.gemma.layers[0].mlp.down_proj.weight
    assert torch.equal(ours, _saved(saved, "layers.0.mlp.down_proj.weight"))
    assert torch.equal(
        vlm.projector["linear"].weight, _saved(saved, "multi_modal_projector.linear.weight")
    )
    assert torch.equal(
        vlm.vision.embeddings.patch_embedding.weight,
        _saved(saved, "embeddings.patch_embedding.weight"),
    )
    # without a tokenizer the word embeddings are ours (the WordTokenizer's vocabulary)
    assert vlm.gemma.embed_tokens.weight.shape[0] == len(WordTokenizer(VOCAB))
    # the checkpoint's image size (32) is what the tower runs at: 64 px cameras are resized
    assert vlm.image_size == 32 and vlm.tokens_per_image == 16
    out = p(obs(), generator=torch.Generator().manual_seed(1))
    assert out["vla_action", "chunk"].shape == (2, 4, 4)


def test_decodes_at_fs_1_and_10_and_the_prefix_cache_agrees():
    p = tiny_policy()
    q = FlowVLAPolicy(p.config.replace(prefix_cache=False))
    q.load_state_dict(p.state_dict())
    for fs in (1, 10):
        a = p(obs(), fs=fs, generator=torch.Generator().manual_seed(3))["vla_action", "chunk"]
        b = q(obs(), fs=fs, generator=torch.Generator().manual_seed(3))["vla_action", "chunk"]
        assert a.shape == (2, 4, 4) and torch.isfinite(a).all()
        assert torch.allclose(a, b, atol=1e-5)
    # 64 px cameras at patch 8: 64 tokens each, then the words, then the state token
    tokens = p.encoder(obs())["vla_prefix", "tokens"]
    assert tokens.shape[1] == 2 * 64 + p.config.max_instruction_len + 1


def test_a_checkpoint_round_trips_with_weights_only(paligemma_dir, tmp_path):
    path, _ = paligemma_dir
    p = tiny_policy(pretrained_path=str(path), siglip_layers=1, gemma_layers=2)
    p.save(tmp_path / "p.pt")
    raw = torch.load(tmp_path / "p.pt", weights_only=True)  # plain tensors and dicts only
    assert raw["config"]["vlm"]["pretrained_path"] == str(path)
    moved = tmp_path / "gone"
    path.rename(moved)  # the pretrained checkpoint need not exist to load ours
    try:
        q = FlowVLAPolicy.from_checkpoint(tmp_path / "p.pt", expect=p.config)
    finally:
        moved.rename(path)
    a = p(obs(), generator=torch.Generator().manual_seed(5))["vla_action", "chunk"]
    b = q(obs(), generator=torch.Generator().manual_seed(5))["vla_action", "chunk"]
    assert torch.equal(a, b)


def test_freeze_backbone_trains_only_the_rest():
    torch.manual_seed(0)
    cfg = FlowVLAConfig(
        backbone="siglip_gemma", vlm=TINY, vocab=VOCAB, freeze_backbone=True, **HEAD
    )
    p = FlowVLAPolicy(cfg)
    vlm = p.encoder.vlm
    assert not any(x.requires_grad for x in vlm.tower_parameters())
    assert all(x.requires_grad for x in vlm.out.parameters())
    batch = obs()
    batch["vla_action", "chunk"] = torch.rand(2, 4, 4) * 2 - 1
    batch["action_is_pad"] = torch.zeros(2, 4, dtype=torch.bool)
    p.loss_module()(batch)["loss_flow"].backward()
    assert all(x.grad is None for x in vlm.tower_parameters())
    assert vlm.out.weight.grad is not None


def test_bad_backbone_inputs_are_refused_by_name(paligemma_dir, tmp_path):
    path, _ = paligemma_dir
    with pytest.raises(BackboneError, match="is not a directory"):
        tiny_policy(pretrained_path=str(tmp_path / "nowhere"))
    gemma_only = tmp_path / "gemma"
    transformers.GemmaModel(
        transformers.GemmaConfig(vocab_size=64, hidden_size=32, intermediate_size=64,
                                 num_hidden_layers=1, num_attention_heads=2,
                                 num_key_value_heads=1, head_dim=16)
    ).save_pretrained(gemma_only)  # fmt: skip
    with pytest.raises(BackboneError, match="is a 'gemma' checkpoint"):
        tiny_policy(pretrained_path=str(gemma_only))
    with pytest.raises(BackboneError, match="vlm.gemma_layers=5 but the checkpoint .* has only 2"):
        tiny_policy(pretrained_path=str(path), gemma_layers=5)
    with pytest.raises(BackboneError, match="vlm.siglip_layers=3 but the checkpoint"):
        tiny_policy(pretrained_path=str(path), siglip_layers=3)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text((path / "config.json").read_text())
    with pytest.raises(BackboneError, match="holds no .safetensors"):
        tiny_policy(pretrained_path=str(broken))
    with pytest.raises(ValueError, match="film=True is a lever of the cnn backbone"):
        FlowVLAConfig(backbone="siglip_gemma", vocab=VOCAB, film=True)
    with pytest.raises(ValueError, match="unknown fields \\['layers'\\]"):
        FlowVLAConfig(backbone="siglip_gemma", vocab=VOCAB, vlm={"layers": 2})
    with pytest.raises(ValueError, match="VLMConfig.gemma_layers must be an integer >= 1"):
        FlowVLAConfig(backbone="siglip_gemma", vocab=VOCAB, vlm={"gemma_layers": 0})
    with pytest.raises(ValueError, match="backbone must be one of"):
        FlowVLAConfig(backbone="resnet", vocab=VOCAB)
    assert json.loads((path / "config.json").read_text())["model_type"] == "paligemma"


def test_a_local_tokenizer_feeds_the_pretrained_word_embeddings(paligemma_dir, tmp_path):
    from tokenizers import Tokenizer, models, pre_tokenizers

    path, saved = paligemma_dir
    words = ["[PAD]", "[UNK]", *sorted({w for t in TEXTS for w in t.split()})]
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="[PAD]", unk_token="[UNK]"
    )
    fast.save_pretrained(tmp_path / "tok")
    p = tiny_policy(pretrained_path=str(path), tokenizer_path=str(tmp_path / "tok"))
    vlm = p.encoder.vlm
    assert torch.equal(vlm.gemma.embed_tokens.weight, _saved(saved, "embed_tokens.weight"))
    ids, valid = vlm.encode_text(TEXTS, 8, None)
    assert ids.shape == (2, 8) and valid[0, :7].all() and not valid[1, 4:].any()
    assert p(obs(), generator=torch.Generator().manual_seed(0))["vla_action", "chunk"].shape == (
        2, 4, 4,
    )  # fmt: skip
    with pytest.raises(BackboneError, match="tokenizer_path .* is not a directory"):
        tiny_policy(tokenizer_path=str(tmp_path / "none"))
