"""Under CPU bf16 autocast the action head's attention is written out (its matmuls in bf16,
its masked softmax in fp32: CPU flash attention's bf16 backward runs about 9x its fp32 one),
the word encoder's few-token layers stay fp32, and a uint8 camera image goes straight to
bf16. Outside autocast every call is unchanged."""

from __future__ import annotations

import pytest
import torch

from torchrl_flowvla.components.encoders import LanguageEncoder, _unit_image
from torchrl_flowvla.components.heads import _attention

SDPA = torch.nn.functional.scaled_dot_product_attention


def _qkv(dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 4, 7, 16, generator=g).to(dtype) for _ in range(3))
    mask = torch.ones(2, 1, 7, 7, dtype=torch.bool)
    mask[1, :, :, 5:] = False
    return q, k, v, mask


def test_the_head_attention_under_cpu_autocast_is_sdpa_within_bf16_rounding():
    q, k, v, mask = _qkv(torch.bfloat16)
    leaves = [x.clone().requires_grad_() for x in (q, k, v)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = _attention(*leaves, mask, 0.0)
    assert out.dtype == torch.bfloat16
    ref_leaves = [x.float().requires_grad_() for x in (q, k, v)]
    expected = SDPA(*ref_leaves, attn_mask=mask)
    torch.testing.assert_close(out.float(), expected, rtol=0, atol=3e-2)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
    out.backward(g.to(out.dtype))
    expected.backward(g)
    for mine, ref in zip(leaves, ref_leaves, strict=True):
        torch.testing.assert_close(mine.grad.float(), ref.grad, rtol=0, atol=5e-2)
    # a masked key is ignored exactly: changing its value changes nothing
    v2 = v.clone()
    v2[1, :, 5:] = 100.0
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(_attention(q, k, v2, mask, 0.0), _attention(q, k, v, mask, 0.0))


def test_the_head_attention_with_dropout_under_cpu_autocast_is_fp32_sdpa():
    q, k, v, mask = _qkv(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = _attention(q, k, v, mask, 0.5)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()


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


def test_a_uint8_image_is_unchanged_outside_autocast_and_bf16_under_it():
    image = torch.arange(256, dtype=torch.uint8).reshape(1, 1, 16, 16)
    unsigned, signed = _unit_image(image, signed=False), _unit_image(image, signed=True)
    assert torch.equal(unsigned, image.float() / 255.0)  # the fp32 arithmetic as it was
    assert torch.equal(signed, image.float() / 255.0 * 2.0 - 1.0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fast_unsigned = _unit_image(image, signed=False)
        fast_signed = _unit_image(image, signed=True)
    assert fast_unsigned.dtype == fast_signed.dtype == torch.bfloat16
    # for every byte, exactly the bf16 value the first convolution's cast of the fp32 gave
    assert torch.equal(fast_unsigned, unsigned.bfloat16())
    assert torch.equal(fast_signed, signed.bfloat16())
    assert fast_signed[0, 0, 0, 0] == -1.0 and fast_signed[0, 0, -1, -1] == 1.0


@pytest.mark.parametrize("signed", [False, True])
def test_a_float_image_is_never_written_in_place(signed):
    image = torch.rand(1, 3, 4, 4)
    before = image.clone()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = _unit_image(image, signed=signed)
    assert torch.equal(image, before)
    assert out.dtype == torch.float32
    assert torch.equal(out, before * 2.0 - 1.0 if signed else before)
