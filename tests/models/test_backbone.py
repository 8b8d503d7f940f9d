"""Backbones: output contract, LoRA freezing, local DINOv3 loading."""

import pytest
import torch

from lightning_canon.models.backbone import ConvBackbone, DINOv3Backbone, TinyViTBackbone

TINY_DINO = {
    "hidden_size": 32,
    "intermediate_size": 64,
    "num_hidden_layers": 4,
    "num_attention_heads": 2,
    "patch_size": 16,
    "image_size": 64,
    "num_register_tokens": 4,
}


def tiny_dino(**kwargs) -> DINOv3Backbone:
    torch.manual_seed(0)
    return DINOv3Backbone(None, layers=(0, 1, 2, 3), config_overrides=TINY_DINO, **kwargs)


def test_dinov3_maps_on_patch_grid():
    net = tiny_dino()
    feats = net(torch.rand(2, 3, 64, 64))
    assert [tuple(f.shape) for f in feats] == [(2, 32, 4, 4)] * 4
    assert net.out_channels == [32] * 4 and net.patch_size == 16 and net.strides == [16] * 4


def test_dinov3_features_are_normed_block_outputs():
    net = tiny_dino(lora_rank=0).eval()
    images = torch.rand(1, 3, 64, 64)
    out = net.vit(pixel_values=net.normalize(images), output_hidden_states=True)
    feats = net(images)
    # The last selected block is the last block: its normed tokens are the model's output.
    expected = out.last_hidden_state[:, 5:].transpose(1, 2).reshape(1, 32, 4, 4)
    torch.testing.assert_close(feats[-1], expected)


def test_dinov3_lora_only_trainable():
    net = tiny_dino()
    trainable = [n for n, p in net.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    assert {n.split(".attention.")[1].split(".")[0] for n in trainable} == {"q_proj", "v_proj"}
    # rank 8 A and B on q and v of each of the 4 blocks
    assert len(trainable) == 4 * 2 * 2


def test_dinov3_save_pretrained_round_trip(tmp_path):
    net = tiny_dino(lora_rank=0)
    net.vit.save_pretrained(tmp_path / "dino")
    loaded = DINOv3Backbone(str(tmp_path / "dino"), layers=(0, 1, 2, 3), lora_rank=0)
    for (name, a), (_, b) in zip(
        net.vit.state_dict().items(), loaded.vit.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, msg=name)
    images = torch.rand(1, 3, 64, 64)
    torch.testing.assert_close(net.eval()(images)[2], loaded.eval()(images)[2])


def test_dinov3_single_weights_file(tmp_path):
    net = tiny_dino(lora_rank=0)
    net.vit.save_pretrained(tmp_path)
    loaded = DINOv3Backbone(str(tmp_path / "model.safetensors"), layers=(1, 3))
    torch.testing.assert_close(
        net.vit.state_dict()["norm.weight"], loaded.vit.state_dict()["norm.weight"]
    )


def test_dinov3_pth_with_legacy_keys(tmp_path):
    net = tiny_dino(lora_rank=0)
    net.vit.config.save_pretrained(tmp_path)
    # Checkpoints written by transformers 4.x name the blocks "layer.i" instead of "model.layer.i".
    state = {k.replace("model.layer.", "layer."): v for k, v in net.vit.state_dict().items()}
    torch.save(state, tmp_path / "weights.pth")
    loaded = DINOv3Backbone(str(tmp_path / "weights.pth"), layers=(3,), lora_rank=0)
    for name, value in net.vit.state_dict().items():
        torch.testing.assert_close(loaded.vit.state_dict()[name], value, msg=name)


def test_dinov3_incompatible_checkpoint_raises(tmp_path):
    net = tiny_dino(lora_rank=0)
    net.vit.config.save_pretrained(tmp_path)
    state = {k.replace("attention.q_proj", "attn.qkv"): v for k, v in net.vit.state_dict().items()}
    torch.save(state, tmp_path / "meta_style.pth")
    with pytest.raises(ValueError, match="missing_keys"):
        DINOv3Backbone(str(tmp_path / "meta_style.pth"), layers=(3,), lora_rank=0)


def test_dinov3_missing_path_is_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="weights"):
        DINOv3Backbone(str(tmp_path / "nope"), config_overrides=TINY_DINO)


def test_tinyvit_contract():
    net = TinyViTBackbone(
        image_size=32, patch_size=8, embed_dim=24, depth=3, num_heads=2, layers=(0, 1, 2, 2)
    )
    feats = net(torch.rand(2, 3, 32, 32))
    assert [tuple(f.shape) for f in feats] == [(2, 24, 4, 4)] * 4
    # A different input size resizes the position table.
    assert tuple(net(torch.rand(1, 3, 48, 48))[0].shape) == (1, 24, 6, 6)


def test_tinyvit_lora_option():
    net = TinyViTBackbone(
        image_size=32,
        patch_size=8,
        embed_dim=24,
        depth=2,
        num_heads=2,
        layers=(0, 1, 1, 1),
        lora_rank=4,
    )
    trainable = [n for n, p in net.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)


def test_conv_backbone_strides():
    net = ConvBackbone(channels=(8, 16, 32, 64), first_stride=2)
    feats = net(torch.rand(2, 3, 64, 64))
    assert net.strides == [2, 4, 8, 16]
    assert [tuple(f.shape) for f in feats] == [
        (2, 8, 32, 32),
        (2, 16, 16, 16),
        (2, 32, 8, 8),
        (2, 64, 4, 4),
    ]


def test_images_are_normalised_inside():
    net = ConvBackbone(channels=(8, 16), first_stride=1)
    torch.testing.assert_close(
        net.normalize(torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)), torch.zeros(1, 3, 1, 1)
    )


def test_bad_image_size_raises():
    with pytest.raises(ValueError, match="patch size"):
        TinyViTBackbone(
            image_size=32, patch_size=8, embed_dim=24, depth=1, num_heads=2, layers=(0,)
        )(torch.rand(1, 3, 30, 30))


def test_dinov3_gradient_checkpointing_matches():
    images = torch.rand(2, 3, 64, 64)
    grads = []
    for checkpointing in (False, True):
        net = tiny_dino(gradient_checkpointing=checkpointing, lora_dropout=0.0).train()
        for name, p in net.named_parameters():
            if "lora_B" in name:
                torch.nn.init.constant_(p, 0.05)
        sum(f.square().sum() for f in net(images)).backward()
        grads.append({n: p.grad for n, p in net.named_parameters() if p.requires_grad})
        net.eval()
    assert grads[0].keys() == grads[1].keys()
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], msg=name)
