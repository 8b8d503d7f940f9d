"""Feature pyramid and UPerNet decoder shapes."""

import pytest
import torch

from lightning_canon.models.neck import FeaturePyramid, UPerNetDecoder, conv_norm, group_norm


def test_pyramid_scales():
    neck = FeaturePyramid([16, 16, 16, 16], channels=8)
    feats = neck([torch.rand(2, 16, 8, 8) for _ in range(4)])
    assert [tuple(f.shape) for f in feats] == [
        (2, 8, 32, 32),
        (2, 8, 16, 16),
        (2, 16, 8, 8),
        (2, 16, 4, 4),
    ]
    assert neck.out_channels == [8, 8, 16, 16]


def test_upernet_output_at_finest_level():
    dec = UPerNetDecoder([8, 8, 16, 16], channels=24)
    sizes = [32, 16, 8, 4]
    out = dec([torch.rand(2, c, s, s) for c, s in zip([8, 8, 16, 16], sizes, strict=True)])
    assert out.shape == (2, 24, 32, 32)


def test_group_norm_adapts():
    assert group_norm(512).num_groups == 32
    assert group_norm(24).num_groups == 6
    assert group_norm(16).num_groups == 4
    assert group_norm(3).num_groups == 1


def test_batch_norm_option():
    dec = UPerNetDecoder([8, 8, 16, 16], channels=24, norm="batch")
    norms = [m for m in dec.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    assert norms and not any(isinstance(m, torch.nn.GroupNorm) for m in dec.modules())
    sizes = [32, 16, 8, 4]
    out = dec([torch.rand(2, c, s, s) for c, s in zip([8, 8, 16, 16], sizes, strict=True)])
    assert out.shape == (2, 24, 32, 32)


def test_unknown_norm_is_rejected():
    with pytest.raises(ValueError, match="norm must be one of"):
        conv_norm(8, "layer")
