"""CanonNet end to end on tiny backbones: shapes, gradients, parameter groups."""

import pytest
import torch

from lightning_canon.models import CanonNet, ConvBackbone, DINOv3Backbone, TinyViTBackbone
from lightning_canon.models.heads import CorrespondenceHead, MaskHead
from lightning_canon.models.network import split_parameters

TINY_DINO = {
    "hidden_size": 32,
    "intermediate_size": 64,
    "num_hidden_layers": 3,
    "num_attention_heads": 2,
    "patch_size": 16,
    "image_size": 64,
    "num_register_tokens": 2,
}
SMALL = dict(
    decoder_channels=16,
    mesh_dim=16,
    mesh_depth=2,
    mesh_heads=2,
    mesh_ffn=32,
    embed_dim=8,
    mask_hidden=8,
)


def make_backbone(kind: str) -> torch.nn.Module:
    if kind == "dinov3":
        return DINOv3Backbone(None, layers=(0, 1, 2, 2), lora_rank=4, config_overrides=TINY_DINO)
    if kind == "tinyvit":
        return TinyViTBackbone(
            image_size=64, patch_size=16, embed_dim=24, depth=2, num_heads=2, layers=(0, 1, 1, 1)
        )
    return ConvBackbone(channels=(8, 16, 16, 32), first_stride=4)


@pytest.mark.parametrize(
    ("kind", "grid", "stride"), [("dinov3", 16, 4), ("tinyvit", 16, 4), ("conv", 16, 4)]
)
@pytest.mark.parametrize("num_vertices", [56, 152])
def test_shapes_and_cosine_range(kind, grid, stride, num_vertices):
    torch.manual_seed(0)
    net = CanonNet(make_backbone(kind), num_vertices=num_vertices, **SMALL)
    assert net.feature_stride == stride
    out = net(torch.rand(2, 3, 64, 64), torch.rand(num_vertices, 3) - 0.5)
    assert out["cos_logits"].shape == (2, num_vertices, grid, grid)
    assert out["mask_logits"].shape == (2, grid, grid)
    assert out["features"].shape == (2, 16, grid, grid)
    assert out["vertex_features"].shape == (2, num_vertices, 16)
    assert out["cos_logits"].abs().max() <= 1.0 + 1e-5


@pytest.mark.parametrize("kind", ["dinov3", "tinyvit", "conv"])
def test_backward_reaches_exactly_the_trainable_parameters(kind):
    torch.manual_seed(0)
    net = CanonNet(make_backbone(kind), num_vertices=20, **SMALL)
    if kind == "dinov3":
        # LoRA B starts at zero, which leaves lora_A without gradient at step 0: perturb B.
        for name, p in net.named_parameters():
            if "lora_B" in name:
                torch.nn.init.normal_(p, std=0.1)
    out = net(torch.rand(2, 3, 64, 64), torch.rand(20, 3) - 0.5)
    (out["cos_logits"].square().mean() + out["mask_logits"].mean()).backward()
    for name, p in net.named_parameters():
        if p.requires_grad:
            assert p.grad is not None, name
            assert torch.isfinite(p.grad).all(), name
        else:
            assert p.grad is None, name
    if kind == "dinov3":
        frozen_backbone = [n for n, p in net.backbone.named_parameters() if not p.requires_grad]
        trainable_backbone = [n for n, p in net.backbone.named_parameters() if p.requires_grad]
        assert frozen_backbone and all("lora_" in n for n in trainable_backbone)
        assert all(
            p.requires_grad for n, p in net.named_parameters() if not n.startswith("backbone.")
        )


@pytest.mark.parametrize("kind", ["dinov3", "tinyvit", "conv"])
def test_parameter_groups_partition_trainable(kind):
    net = CanonNet(make_backbone(kind), num_vertices=20, **SMALL)
    groups = net.trainable_parameter_groups()
    ids = [id(p) for g in groups.values() for p in g]
    assert len(ids) == len(set(ids))
    assert set(ids) == {id(p) for p in net.parameters() if p.requires_grad}
    assert bool(groups["lora"]) == (kind == "dinov3")
    no_decay = {id(p) for p in groups["no_decay"]}
    assert id(net.mesh_decoder.query_embed.weight) in no_decay
    assert all(p.ndim > 1 for p in groups["decay"])
    for name, p in net.named_parameters():
        if name.endswith(".bias") or ".norm" in name:
            assert id(p) not in {id(q) for q in groups["decay"]}, name
    if kind == "tinyvit":
        assert id(net.backbone.pos_embed) in no_decay


def test_split_parameters_skips_frozen():
    net = CanonNet(make_backbone("conv"), num_vertices=8, **SMALL)
    for p in net.backbone.parameters():
        p.requires_grad_(False)
    ids = {id(p) for g in split_parameters(net).values() for p in g}
    assert not ids & {id(p) for p in net.backbone.parameters()}


def test_native_pyramid_at_finer_stride():
    net = CanonNet(ConvBackbone(channels=(8, 8, 16, 16), first_stride=2), num_vertices=8, **SMALL)
    assert net.pyramid_kind == "native" and net.feature_stride == 2
    out = net(torch.rand(1, 3, 32, 32), torch.rand(8, 3))
    assert out["cos_logits"].shape == (1, 8, 16, 16)


def test_vit_pyramid_rejects_multiscale_backbone():
    with pytest.raises(ValueError, match="one grid"):
        CanonNet(ConvBackbone(channels=(8, 8, 16, 16)), num_vertices=8, pyramid="vit", **SMALL)


def test_heads_contract():
    head = CorrespondenceHead(pixel_dim=6, vertex_dim=5, embed_dim=4)
    cos = head(torch.randn(2, 6, 3, 3), torch.randn(2, 7, 5))
    assert cos.shape == (2, 7, 3, 3) and cos.abs().max() <= 1.0 + 1e-5
    assert MaskHead(6, hidden=4)(torch.randn(2, 6, 3, 3)).shape == (2, 3, 3)


def test_batch_norm_network_for_the_cpu_demo():
    # The demo's batch-norm variant: every conv norm is BatchNorm, its affine parameters are
    # not decayed, and the whole network still gets gradients.
    torch.manual_seed(0)
    backbone = ConvBackbone(channels=(8, 16, 16, 32), first_stride=4, norm="batch")
    net = CanonNet(backbone, num_vertices=20, **{**SMALL, "mesh_depth": 0}, norm="batch")
    assert not any(isinstance(m, torch.nn.GroupNorm) for m in net.modules())
    bn = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bn
    decay = {id(p) for p in net.trainable_parameter_groups()["decay"]}
    assert not any(id(m.weight) in decay for m in bn)
    out = net(torch.rand(4, 3, 64, 64), torch.rand(20, 3) - 0.5)
    (out["cos_logits"].square().mean() + out["mask_logits"].mean()).backward()
    assert all(p.grad is not None for p in net.parameters())
