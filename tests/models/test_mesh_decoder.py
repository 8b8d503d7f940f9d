"""Vertex-query decoder and the 2D sine encoding."""

import pytest
import torch

from lightning_canon.models.mesh_decoder import MeshDecoder, sine_position_encoding_2d


def test_sine_encoding_shape_and_distinct():
    pe = sine_position_encoding_2d(4, 6, 16)
    assert pe.shape == (24, 16)
    assert torch.unique(pe, dim=0).shape[0] == 24
    assert pe.abs().max() <= 1.0


def test_decoder_shape_and_vertex_dependence():
    torch.manual_seed(0)
    dec = MeshDecoder(10, dim=16, depth=2, heads=2, ffn_dim=32, dropout=0.0, pixel_dim=12).eval()
    feats = torch.rand(3, 12, 5, 5)
    vertices = torch.rand(10, 3)
    out = dec(feats, vertices)
    assert out.shape == (3, 10, 16)
    assert not torch.allclose(out, dec(feats, vertices.flip(0)))


def test_decoder_rejects_wrong_vertex_count():
    dec = MeshDecoder(10, dim=16, depth=1, heads=2, ffn_dim=32)
    with pytest.raises(ValueError, match="vertices"):
        dec(torch.rand(1, 16, 4, 4), torch.rand(9, 3))


def test_batched_equals_per_image():
    torch.manual_seed(0)
    dec = MeshDecoder(7, dim=16, depth=3, heads=2, ffn_dim=32, pixel_dim=8).eval()
    feats = torch.rand(3, 8, 4, 4)
    vertices = torch.rand(7, 3)
    batched = dec(feats, vertices)
    single = torch.cat([dec(feats[i : i + 1], vertices) for i in range(3)])
    torch.testing.assert_close(batched, single, atol=1e-5, rtol=1e-5)


def test_depth_zero_features_are_grounded_in_the_vertices():
    # Without layers the features are norm(query + MLP(xyz)): nearby vertices start alike, and
    # the output is per image like that of a decoder with layers.
    torch.manual_seed(0)
    dec = MeshDecoder(3, dim=16, depth=0, pixel_dim=8)
    vertices = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.02, 1.0], [0.0, 0.0, -1.0]])
    out = dec(torch.rand(2, 8, 4, 4), vertices)
    assert out.shape == (2, 3, 16)
    near = torch.cosine_similarity(out[0, 0], out[0, 1], dim=0)
    far = torch.cosine_similarity(out[0, 0], out[0, 2], dim=0)
    assert near > 0.95 and far < near - 0.1
    out.sum().backward()
    assert dec.vertex_pos[0].weight.grad is not None
    assert dec.query_embed.weight.grad is not None


def test_depth_zero_does_not_read_the_pixel_features():
    torch.manual_seed(0)
    dec = MeshDecoder(3, dim=16, depth=0, pixel_dim=8)
    calls = []
    dec.input_proj.register_forward_hook(lambda *args: calls.append(1))
    vertices = torch.randn(3, 3)
    a = dec(torch.rand(2, 8, 4, 4), vertices)
    b = dec(torch.rand(2, 8, 4, 4), vertices)
    assert torch.equal(a, b) and not calls
