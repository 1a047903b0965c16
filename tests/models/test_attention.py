"""The SDPA attention blocks match nn.MultiheadAttention and AG-Pose's pre-LN layout."""

from __future__ import annotations

import torch
from torch import nn

from gce.models.attention import (
    AttnLayer,
    CrossSelfAttnBlock,
    MultiheadAttention,
    SelfAttnBlock,
    SelfAttnLayer,
)


def _reference_mha(ours: MultiheadAttention) -> nn.MultiheadAttention:
    ref = nn.MultiheadAttention(ours.embed_dim, ours.num_heads, batch_first=True)
    ref.load_state_dict(ours.state_dict())  # same parameter names and shapes
    return ref


def test_mha_matches_torch_for_self_cross_and_separate_inputs() -> None:
    torch.manual_seed(0)
    ours = MultiheadAttention(16, 4)
    ref = _reference_mha(ours)
    q, kv, v = torch.randn(2, 5, 16), torch.randn(2, 7, 16), torch.randn(2, 7, 16)
    for args in ((q, q, q), (q, kv, kv), (q, kv, v)):
        expected, _ = ref(*args, need_weights=False)
        torch.testing.assert_close(ours(*args), expected, atol=1e-5, rtol=1e-5)


def test_mha_state_dict_loads_from_torch_module() -> None:
    ref = nn.MultiheadAttention(8, 2, batch_first=True)
    ours = MultiheadAttention(8, 2)
    assert set(ours.state_dict()) == set(ref.state_dict())
    ours.load_state_dict(ref.state_dict())
    x = torch.randn(1, 3, 8)
    torch.testing.assert_close(ours(x, x, x), ref(x, x, x, need_weights=False)[0])


def test_mha_rejects_indivisible_heads() -> None:
    try:
        MultiheadAttention(10, 4)
    except ValueError as err:
        assert "divisible" in str(err)
    else:
        raise AssertionError("expected ValueError")


def test_cross_self_block_is_prenorm_cross_then_self_then_ffn() -> None:
    torch.manual_seed(1)
    block = CrossSelfAttnBlock(d_model=16, num_heads=2, dim_ffn=8).eval()
    q, feats = torch.randn(2, 4, 16), torch.randn(2, 9, 16)
    cross, self_attn = _reference_mha(block.multihead_attn), _reference_mha(block.self_attn)
    x = q + cross(block.norm1(q), feats, feats, need_weights=False)[0]
    n2 = block.norm2(x)
    x = x + self_attn(n2, n2, n2, need_weights=False)[0]
    expected = x + block.ffn(block.norm3(x))
    torch.testing.assert_close(block(q, feats), expected, atol=1e-5, rtol=1e-5)


def test_self_block_and_layers_keep_shapes_and_agpose_key_names() -> None:
    block = SelfAttnBlock(d_model=16, num_heads=2, dim_ffn=8)
    x = torch.randn(3, 5, 16, requires_grad=True)
    out = block(x)
    assert out.shape == x.shape
    out.sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    layer = AttnLayer(2, 16, 2, 8)
    assert layer(torch.randn(2, 4, 16), torch.randn(2, 6, 16)).shape == (2, 4, 16)
    keys = set(layer.state_dict())
    assert "attn_blocks.1.multihead_attn.in_proj_weight" in keys
    assert "attn_blocks.1.ffn.3.weight" in keys and "attn_blocks.0.norm3.bias" in keys
    keys = set(SelfAttnLayer(2, 16, 2, 8).state_dict())
    assert "attn_blocks.1.self_attn.out_proj.weight" in keys
    assert "attn_blocks.1.norm2.weight" in keys


def test_blocks_are_residual_identity_when_branches_output_zero() -> None:
    block = SelfAttnBlock(d_model=8, num_heads=2, dim_ffn=8)
    for linear in (block.self_attn.out_proj, block.ffn[3]):
        nn.init.zeros_(linear.weight)
        nn.init.zeros_(linear.bias)
    x = torch.randn(2, 3, 8)
    torch.testing.assert_close(block(x), x)
