"""Under CPU bf16 autocast the attention stays fp32 (CPU flash attention's bf16 backward runs
about 9x its fp32 one): the action head's attention and the word encoder's layers. Outside
autocast every call is unchanged."""

from __future__ import annotations

import torch

from torchrl_flowvla.components.encoders import LanguageEncoder
from torchrl_flowvla.components.heads import _attention


def _qkv(dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 4, 7, 16, generator=g).to(dtype) for _ in range(3))
    mask = torch.ones(2, 1, 7, 7, dtype=torch.bool)
    mask[1, :, :, 5:] = False
    return q, k, v, mask


def test_the_head_attention_runs_in_fp32_under_cpu_autocast():
    q, k, v, mask = _qkv(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = _attention(q, k, v, mask, 0.0)
    assert out.dtype == torch.float32
    expected = torch.nn.functional.scaled_dot_product_attention(
        q.float(), k.float(), v.float(), attn_mask=mask
    )
    torch.testing.assert_close(out, expected, rtol=0, atol=0)


def test_the_head_attention_is_plain_sdpa_outside_autocast():
    q, k, v, mask = _qkv()
    expected = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    torch.testing.assert_close(_attention(q, k, v, mask, 0.0), expected, rtol=0, atol=0)
    qb, kb, vb = q.bfloat16(), k.bfloat16(), v.bfloat16()  # bf16 inputs, no autocast: bf16
    assert _attention(qb, kb, vb, mask, 0.0).dtype == torch.bfloat16


def test_the_word_encoder_gives_its_fp32_tokens_under_cpu_autocast():
    torch.manual_seed(0)
    encoder = LanguageEncoder(20, 32, max_len=8, layers=2, heads=4).eval()
    ids = torch.randint(1, 20, (3, 8))
    mask = torch.ones(3, 8, dtype=torch.bool)
    mask[2, 5:] = False
    fp32 = encoder(ids, mask)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = encoder(ids, mask)
    assert mixed.dtype == torch.float32
    torch.testing.assert_close(mixed, fp32, rtol=0, atol=0)
