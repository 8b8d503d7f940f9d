"""DINOv3 weights in Meta's original key layout load into the Hugging Face-based backbone.

The fixture is a tiny random state dict with the names and shapes of Meta's
``DinoVisionTransformer`` (facebookresearch/dinov3: ``dinov3/models/vision_transformer.py``,
``dinov3/layers/{attention,block,layer_scale,patch_embed,rope_position_encoding,ffn_layers}.py``)
with the settings of the released ViT-L/16 (``dinov3/hub/backbones.py::dinov3_vitl16``:
qkv bias with ``mask_k_bias``, layer scale, 4 storage tokens, RoPE base 100, LayerNorm eps 1e-5).

The reference is ``meta_reference_features`` below, the original model's forward written out
from those files (``get_intermediate_layers(n=layers, norm=True)``): fused qkv reshaped to
(B, N, 3, heads, D_h), the bias multiplied by ``bias_mask``, RoPE with
``angles = 2 pi coords / periods`` on the patch tokens only, layer scale, final norm. It shares
no code with the loader, so a wrong q/k/v order, head layout, RoPE convention or a forgotten
bias mask shows up as a different output.
"""

import math

import pytest
import torch
import torch.nn.functional as F

from lightning_canon.models.backbone import DINOv3Backbone

DIM, DEPTH, HEADS, PATCH, REGISTERS = 64, 2, 4, 16, 4
HEAD_DIM = DIM // HEADS
EPS = 1e-5  # "layernormbf16" in dinov3/models/vision_transformer.py


def meta_state_dict(
    seed: int = 0,
    *,
    swiglu: bool = False,
    mask_k_bias: bool = True,
    layer_scale: bool = True,
    untie_cls_norm: bool = False,
    rope_base: float = 100.0,
) -> dict[str, torch.Tensor]:
    """Random weights under Meta's names and shapes (a plain ``state_dict()`` of the model)."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape, scale=0.2):
        return torch.randn(*shape, generator=g) * scale

    hidden_mlp = 4 * DIM
    sd = {
        "cls_token": rnd(1, 1, DIM),
        "storage_tokens": rnd(1, REGISTERS, DIM),
        "mask_token": rnd(1, DIM),  # (1, D) in the original, (1, 1, D) in the port
        "patch_embed.proj.weight": rnd(DIM, 3, PATCH, PATCH, scale=0.05),
        "patch_embed.proj.bias": rnd(DIM),
        # RopePositionEmbedding._init_weights with `base`: base ** (2 k / (D_h / 2)), k < D_h / 4
        "rope_embed.periods": rope_base
        ** (2 * torch.arange(HEAD_DIM // 4, dtype=torch.float32) / (HEAD_DIM // 2)),
        "norm.weight": 1 + rnd(DIM),
        "norm.bias": rnd(DIM),
    }
    if untie_cls_norm:
        sd["cls_norm.weight"] = 1 + rnd(DIM)
        sd["cls_norm.bias"] = rnd(DIM)
    for i in range(DEPTH):
        b = f"blocks.{i}."
        sd[b + "norm1.weight"] = 1 + rnd(DIM)
        sd[b + "norm1.bias"] = rnd(DIM)
        sd[b + "attn.qkv.weight"] = rnd(3 * DIM, DIM)
        sd[b + "attn.qkv.bias"] = rnd(3 * DIM)  # non-zero on the key third too
        if mask_k_bias:
            # LinearKMaskedBias.bias_mask as init_weights_vit sets it: 1, 0 (key third), 1.
            mask = torch.ones(3 * DIM)
            mask[DIM : 2 * DIM] = 0
            sd[b + "attn.qkv.bias_mask"] = mask
        sd[b + "attn.proj.weight"] = rnd(DIM, DIM)
        sd[b + "attn.proj.bias"] = rnd(DIM)
        if layer_scale:
            sd[b + "ls1.gamma"] = 0.5 + rnd(DIM)
            sd[b + "ls2.gamma"] = 0.5 + rnd(DIM)
        sd[b + "norm2.weight"] = 1 + rnd(DIM)
        sd[b + "norm2.bias"] = rnd(DIM)
        if swiglu:
            d = int(hidden_mlp * 2 / 3)
            d += -d % 8  # SwiGLUFFN(align_to=8)
            sd[b + "mlp.w1.weight"] = rnd(d, DIM)
            sd[b + "mlp.w1.bias"] = rnd(d)
            sd[b + "mlp.w2.weight"] = rnd(d, DIM)
            sd[b + "mlp.w2.bias"] = rnd(d)
            sd[b + "mlp.w3.weight"] = rnd(DIM, d)
            sd[b + "mlp.w3.bias"] = rnd(DIM)
        else:
            sd[b + "mlp.fc1.weight"] = rnd(hidden_mlp, DIM)
            sd[b + "mlp.fc1.bias"] = rnd(hidden_mlp)
            sd[b + "mlp.fc2.weight"] = rnd(DIM, hidden_mlp)
            sd[b + "mlp.fc2.bias"] = rnd(DIM)
    return sd


def _rope_sin_cos(periods: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    # normalize_coords="separate", coordinates of patch centres in [-1, 1]
    ch = torch.arange(0.5, h) / h
    cw = torch.arange(0.5, w) / w
    coords = torch.stack(torch.meshgrid(ch, cw, indexing="ij"), dim=-1).flatten(0, 1) * 2 - 1
    angles = 2 * math.pi * coords[:, :, None] / periods[None, None, :]  # (hw, 2, D_h / 4)
    angles = angles.flatten(1, 2).tile(2)  # (hw, D_h)
    return torch.sin(angles), torch.cos(angles)


def _rope(x: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return x * cos + torch.cat([-x2, x1], dim=-1) * sin


def meta_reference_features(
    sd: dict[str, torch.Tensor], images: torch.Tensor, layers: tuple[int, ...]
) -> list[torch.Tensor]:
    """The original model's normed intermediate patch features, (B, D, h, w) per layer.

    ``images`` are already ImageNet-normalised.
    """
    ln = lambda x, p: F.layer_norm(x, (DIM,), sd[p + ".weight"], sd[p + ".bias"], EPS)
    x = F.conv2d(images, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=PATCH)
    bsz, _, h, w = x.shape
    x = x.flatten(2).transpose(1, 2)  # (B, hw, D)
    prefix = [sd["cls_token"].expand(bsz, -1, -1)]
    if "storage_tokens" in sd:
        prefix.append(sd["storage_tokens"].expand(bsz, -1, -1))
    n_prefix = sum(t.shape[1] for t in prefix)
    x = torch.cat(prefix + [x], dim=1)  # (B, N, D)
    sin, cos = _rope_sin_cos(sd["rope_embed.periods"], h, w)
    outs = []
    for i in range(DEPTH):
        b = f"blocks.{i}."
        bias = sd[b + "attn.qkv.bias"] * sd.get(b + "attn.qkv.bias_mask", 1.0)
        qkv = F.linear(ln(x, b + "norm1"), sd[b + "attn.qkv.weight"], bias)
        q, k, v = qkv.reshape(bsz, x.shape[1], 3, HEADS, HEAD_DIM).unbind(2)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, heads, N, D_h)
        q = torch.cat([q[:, :, :n_prefix], _rope(q[:, :, n_prefix:], sin, cos)], dim=2)
        k = torch.cat([k[:, :, :n_prefix], _rope(k[:, :, n_prefix:], sin, cos)], dim=2)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(bsz, -1, DIM)
        a = F.linear(a, sd[b + "attn.proj.weight"], sd[b + "attn.proj.bias"])
        x = x + a * sd.get(b + "ls1.gamma", 1.0)
        y = ln(x, b + "norm2")
        if b + "mlp.w1.weight" in sd:
            y1 = F.linear(y, sd[b + "mlp.w1.weight"], sd[b + "mlp.w1.bias"])
            y2 = F.linear(y, sd[b + "mlp.w2.weight"], sd[b + "mlp.w2.bias"])
            y = F.linear(F.silu(y1) * y2, sd[b + "mlp.w3.weight"], sd[b + "mlp.w3.bias"])
        else:
            y = F.gelu(F.linear(y, sd[b + "mlp.fc1.weight"], sd[b + "mlp.fc1.bias"]))
            y = F.linear(y, sd[b + "mlp.fc2.weight"], sd[b + "mlp.fc2.bias"])
        x = x + y * sd.get(b + "ls2.gamma", 1.0)
        if i in layers:
            patches = ln(x, "norm")[:, n_prefix:]
            outs.append(patches.transpose(1, 2).reshape(bsz, DIM, h, w))
    return outs


VARIANTS = {
    "vitl16_like": {},
    "swiglu_unmasked_no_layerscale_untied": {
        "swiglu": True,
        "mask_k_bias": False,
        "layer_scale": False,
        "untie_cls_norm": True,
    },
}


@pytest.mark.parametrize("variant", VARIANTS)
def test_meta_checkpoint_gives_the_original_models_features(tmp_path, variant):
    sd = meta_state_dict(**VARIANTS[variant])
    torch.save(sd, tmp_path / "dinov3_tiny_pretrain.pth")
    net = DINOv3Backbone(str(tmp_path / "dinov3_tiny_pretrain.pth"), layers=(0, 1), lora_rank=0)
    net.eval()
    images = torch.rand(2, 3, 64, 48, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ours = net(images)
        reference = meta_reference_features(sd, net.normalize(images), layers=(0, 1))
    for a, b in zip(ours, reference, strict=True):
        assert a.shape == (2, DIM, 4, 3)
        torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-4)
    cfg = net.vit.config
    assert (cfg.num_attention_heads, cfg.num_register_tokens, cfg.rope_theta) == (HEADS, 4, 100.0)
    assert cfg.key_bias is (variant != "vitl16_like")  # masked off in the released models
    assert cfg.use_gated_mlp is VARIANTS[variant].get("swiglu", False)
    hf = net.vit.state_dict()
    torch.testing.assert_close(hf["embeddings.mask_token"], sd["mask_token"].view(1, 1, DIM))
    torch.testing.assert_close(hf["embeddings.register_tokens"], sd["storage_tokens"])


def test_meta_checkpoint_without_the_mask_would_differ(tmp_path):
    """The fixture's key bias is non-zero, so the bias mask matters for the output."""
    sd = meta_state_dict()
    unmasked = {k: v for k, v in sd.items() if not k.endswith("bias_mask")}
    images = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    a = meta_reference_features(sd, images, layers=(1,))[0]
    b = meta_reference_features(unmasked, images, layers=(1,))[0]
    assert (a - b).abs().max() > 1e-3


def test_meta_checkpoint_trains_lora_on_q_and_v(tmp_path):
    torch.save(meta_state_dict(), tmp_path / "w.pth")
    net = DINOv3Backbone(str(tmp_path / "w.pth"), layers=(1,), lora_rank=4)
    trainable = {n for n, p in net.named_parameters() if p.requires_grad}
    assert len(trainable) == DEPTH * 2 * 2
    assert {n.split(".attention.")[1].split(".")[0] for n in trainable} == {"q_proj", "v_proj"}
    net(torch.rand(1, 3, 32, 32)).pop().sum().backward()


def test_meta_layout_as_safetensors(tmp_path):
    from safetensors.torch import save_file

    sd = meta_state_dict(seed=3)
    save_file(sd, str(tmp_path / "meta.safetensors"))
    net = DINOv3Backbone(str(tmp_path / "meta.safetensors"), layers=(1,), lora_rank=0).eval()
    images = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(
            net(images)[0],
            meta_reference_features(sd, net.normalize(images), layers=(1,))[0],
            atol=2e-5,
            rtol=1e-4,
        )


def test_overrides_apply_to_a_meta_checkpoint(tmp_path):
    torch.save(meta_state_dict(), tmp_path / "w.pth")
    net = DINOv3Backbone(
        str(tmp_path / "w.pth"), layers=(1,), lora_rank=0, config_overrides={"layer_norm_eps": 1e-6}
    )
    assert net.vit.norm.eps == 1e-6


def _one_line_error(path, **kwargs) -> str:
    with pytest.raises(ValueError) as info:
        DINOv3Backbone(str(path), layers=(1,), lora_rank=0, **kwargs)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_a_file_of_neither_layout_is_named_clearly(tmp_path):
    torch.save(
        {"encoder.0.weight": torch.zeros(2, 2), "head.bias": torch.zeros(2)}, tmp_path / "x.pth"
    )
    message = _one_line_error(tmp_path / "x.pth")
    assert "neither Meta's original key layout nor the Hugging Face one" in message
    assert "patch_embed.proj.weight" in message and "embeddings.patch_embeddings.weight" in message
    assert "encoder.0.weight" in message and "head.bias" in message


def test_meta_checkpoint_with_missing_and_unknown_keys(tmp_path):
    sd = meta_state_dict()
    del sd["blocks.1.norm2.weight"]
    sd["blocks.0.attn.extra.weight"] = torch.zeros(3)
    sd["teacher_head.weight"] = torch.zeros(3)
    torch.save(sd, tmp_path / "broken.pth")
    message = _one_line_error(tmp_path / "broken.pth")
    assert "Meta's original key layout" in message
    assert "layer.1.norm2.weight" in message  # the model key left unfilled
    assert "blocks.0.attn.extra.weight" in message and "teacher_head.weight" in message


def test_meta_checkpoint_with_a_wrong_shape(tmp_path):
    sd = meta_state_dict()
    sd["blocks.0.attn.qkv.weight"] = sd["blocks.0.attn.qkv.weight"][: 2 * DIM]
    torch.save(sd, tmp_path / "bad.pth")
    message = _one_line_error(tmp_path / "bad.pth")
    assert "blocks.0.attn.qkv.weight" in message and "mismatched" in message


def test_meta_checkpoint_head_count_must_fit_the_rope(tmp_path):
    torch.save(meta_state_dict(), tmp_path / "w.pth")
    message = _one_line_error(tmp_path / "w.pth", config_overrides={"num_attention_heads": 2})
    assert "rope_embed.periods" in message


def test_uninitialised_bias_mask_is_refused(tmp_path):
    sd = meta_state_dict()
    sd["blocks.0.attn.qkv.bias_mask"] = torch.full((3 * DIM,), math.nan)
    torch.save(sd, tmp_path / "nan.pth")
    assert "bias_mask holds NaN" in _one_line_error(tmp_path / "nan.pth")


def test_a_pickled_object_or_garbage_is_refused(tmp_path):
    torch.save({"model": {"cls_token": torch.zeros(1)}, "args": object()}, tmp_path / "p.pth")
    assert "not a tensors-only state dict" in _one_line_error(tmp_path / "p.pth")
    (tmp_path / "g.pth").write_bytes(b"not a torch file")
    assert "not a tensors-only state dict" in _one_line_error(tmp_path / "g.pth")


def test_legacy_torch_save_format(tmp_path):
    sd = meta_state_dict(seed=4)
    torch.save(sd, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    net = DINOv3Backbone(str(tmp_path / "legacy.pth"), layers=(1,), lora_rank=0).eval()
    images = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(
            net(images)[0],
            meta_reference_features(sd, net.normalize(images), layers=(1,))[0],
            atol=2e-5,
            rtol=1e-4,
        )
