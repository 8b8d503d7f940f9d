"""Image backbones with one interface: [0, 1] images in, a list of feature maps out.

Every backbone here

- takes ``images`` of shape (B, 3, H, W), float in [0, 1], and applies the ImageNet mean/std
  normalisation itself (non-persistent buffers), so callers never normalise;
- returns a list of feature maps ``[(B, C_i, h_i, w_i), ...]``, one per selected layer/stage;
- exposes ``out_channels: list[int]`` (C_i), ``strides: list[int]`` (input pixels per feature
  pixel of each map) and ``patch_size: int`` (the input side length must be a multiple of it).

ViT backbones return every map on the patch grid (all strides equal to the patch size): the neck
builds the multi-scale pyramid from them. CNN backbones return maps at their native strides.

Layer indices are 0-based block indices, as in the paper ("layers 6, 14, 18, 23" of the 24
blocks of ViT-L: 23 is the last block).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from lightning_canon.models.neck import conv_norm

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ImageNormalizer(nn.Module):
    """ImageNet mean/std normalisation of [0, 1] images, as buffers (they follow ``.to()``)."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Normalise images.

        Args:
            images: (B, 3, H, W) float in [0, 1].

        Returns:
            (B, 3, H, W): ``(images - mean) / std``.
        """
        return (images - self.mean) / self.std


def _check_images(images: torch.Tensor, patch_size: int) -> None:
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected images of shape (B, 3, H, W), got {tuple(images.shape)}")
    if images.shape[-2] % patch_size or images.shape[-1] % patch_size:
        raise ValueError(
            f"image size {tuple(images.shape[-2:])} is not a multiple of patch size {patch_size}"
        )


def _check_layers(layers: Sequence[int], depth: int) -> list[int]:
    layers = [int(i) for i in layers]
    if not layers or any(i < 0 or i >= depth for i in layers):
        raise ValueError(f"layers {layers} must be 0-based block indices in [0, {depth - 1}]")
    return layers


def _lora_config(rank: int, alpha: float, dropout: float, targets: Sequence[str]) -> Any:
    from peft import LoraConfig

    return LoraConfig(
        r=rank, lora_alpha=alpha, lora_dropout=dropout, target_modules=list(targets), bias="none"
    )


def _inject_lora(
    module: nn.Module, rank: int, alpha: float, dropout: float, targets: Sequence[str]
) -> None:
    """Freezes ``module`` and adds trainable LoRA adapters (names contain ``lora_``) in place."""
    from peft import inject_adapter_in_model

    for p in module.parameters():
        p.requires_grad_(False)
    inject_adapter_in_model(_lora_config(rank, alpha, dropout, targets), module)
    for name, p in module.named_parameters():
        p.requires_grad_("lora_" in name)


class DINOv3Backbone(nn.Module):
    """DINOv3 ViT (Hugging Face ``DINOv3ViTModel``) with LoRA on the q and v projections.

    The paper inserts LoRA into the q and v parts of the fused qkv projection of every block.
    The Hugging Face port keeps separate ``q_proj`` / ``k_proj`` / ``v_proj`` linears, so LoRA
    on ``q_proj`` and ``v_proj`` is exactly that adaptation (a low-rank update of the q and v
    rows of the fused weight, none on k). All other backbone weights are frozen when ``freeze``.

    Intermediate features: the output of each selected block (0-based), passed through the
    model's final LayerNorm (as DINOv3's ``get_intermediate_layers(norm=True)`` does), CLS and
    register tokens dropped, patch tokens reshaped to the (H/p, W/p) grid.

    Weights are only ever read from local disk (``local_files_only=True``); accepted forms:

    - a folder written by ``save_pretrained`` (``config.json`` + ``model.safetensors``), e.g.
      a Hugging Face DINOv3 snapshot the user downloaded beforehand;
    - a single Hugging Face-format weights file (``.safetensors``, ``.bin`` or ``.pth`` state
      dict with the port's key names) with a ``config.json`` in the same folder, or with the
      architecture given by ``config_overrides``;
    - Meta's original checkpoint as released (``dinov3_vitl16_pretrain_lvd1689m-*.pth``, fused
      ``qkv`` keys), recognised by its key names and mapped onto the port at load time; the
      architecture is read off its tensors (see :mod:`lightning_canon.models.dinov3_checkpoint`),
      ``config_overrides`` still applies, and no ``config.json`` is needed.

    Args:
        weights: path to the weights folder or file; ``None`` builds a randomly initialised model
            from ``DINOv3ViTConfig(**config_overrides)`` (tests, smoke runs).
        layers: 0-based indices of the blocks whose outputs are returned.
        lora_rank: LoRA rank; 0 disables LoRA.
        lora_alpha: LoRA alpha (scaling alpha / rank).
        lora_dropout: dropout on the LoRA input.
        lora_targets: names of the linear modules that receive LoRA (``q_proj``, ``v_proj``).
        config_overrides: ``DINOv3ViTConfig`` fields overriding the loaded (or default) config,
            e.g. ``{"hidden_size": 32, "num_hidden_layers": 4, "patch_size": 16}``.
        freeze: freeze all non-LoRA backbone parameters.
        rope_augmentation: keep DINOv3's training-time RoPE coordinate augmentation
            (shift/jitter/rescale) active in train mode. Off by default: the frozen backbone
            then computes the same features in train and eval mode.
        gradient_checkpointing: recompute block activations in the backward pass (less GPU
            memory for LoRA training of large ViTs, about one extra forward of compute).
    """

    def __init__(
        self,
        weights: str | None = None,
        layers: Sequence[int] = (6, 14, 18, 23),
        lora_rank: int = 8,
        lora_alpha: float = 8.0,
        lora_dropout: float = 0.1,
        lora_targets: Sequence[str] = ("q_proj", "v_proj"),
        config_overrides: dict[str, Any] | None = None,
        freeze: bool = True,
        rope_augmentation: bool = False,
        gradient_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        self.vit = _load_dinov3(weights, dict(config_overrides or {}))
        config = self.vit.config
        if not rope_augmentation:
            config.pos_embed_shift = None
            config.pos_embed_jitter = None
            config.pos_embed_rescale = None
        self.layers = _check_layers(layers, config.num_hidden_layers)
        patch = config.patch_size
        self.patch_size: int = int(patch if isinstance(patch, int) else patch[0])
        self.num_prefix_tokens: int = 1 + int(config.num_register_tokens)
        self.out_channels: list[int] = [int(config.hidden_size)] * len(self.layers)
        self.strides: list[int] = [self.patch_size] * len(self.layers)
        self.normalize = ImageNormalizer()

        if freeze:
            for p in self.vit.parameters():
                p.requires_grad_(False)
        if lora_rank > 0:
            from peft import inject_adapter_in_model

            inject_adapter_in_model(
                _lora_config(lora_rank, lora_alpha, lora_dropout, lora_targets), self.vit
            )
            for name, p in self.vit.named_parameters():
                if "lora_" in name:
                    p.requires_grad_(True)
                elif freeze:
                    p.requires_grad_(False)
        if gradient_checkpointing:
            # transformers 5 renamed the method; 4.x only has the old name.
            enable = getattr(self.vit, "activation_checkpointing_enable", None)
            enable = enable or self.vit.gradient_checkpointing_enable
            enable({"use_reentrant": False})

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """Extract normed intermediate patch features.

        Args:
            images: (B, 3, H, W) float in [0, 1], H and W multiples of ``patch_size``.

        Returns:
            One (B, C, H/p, W/p) map per entry of ``layers``.
        """
        _check_images(images, self.patch_size)
        b, _, h, w = images.shape
        gh, gw = h // self.patch_size, w // self.patch_size
        out = self.vit(pixel_values=self.normalize(images), output_hidden_states=True)
        # hidden_states[0] is the embedding output, hidden_states[i + 1] the output of block i.
        feats = []
        for i in self.layers:
            tokens = self.vit.norm(out.hidden_states[i + 1])[:, self.num_prefix_tokens :]
            feats.append(tokens.transpose(1, 2).reshape(b, -1, gh, gw))  # (B, C, H/p, W/p)
        return feats


class WeightsError(ValueError):
    """Backbone weights that cannot be used (a user mistake: ``train.py`` exits 2 with one line)."""


def _load_dinov3(weights: str | None, overrides: dict[str, Any]) -> nn.Module:
    try:
        return _load_dinov3_unchecked(weights, overrides)
    except ValueError as err:
        if isinstance(err, WeightsError) or weights is None:
            raise
        raise WeightsError(str(err)) from err


def _load_dinov3_unchecked(weights: str | None, overrides: dict[str, Any]) -> nn.Module:
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    if weights is None:
        return DINOv3ViTModel(DINOv3ViTConfig(**overrides))
    path = Path(os.path.expanduser(weights))
    if not path.exists():
        raise FileNotFoundError(
            f"DINOv3 weights not found at '{weights}' (set `weights` in the DINOv3Backbone "
            "init_args to a local save_pretrained folder, a weights file or Meta's original .pth; "
            "nothing is downloaded, or use weights: null with config_overrides for a random "
            "backbone)"
        )
    if path.is_dir():
        if not (path / "config.json").exists():
            raise FileNotFoundError(f"DINOv3 weights folder '{path}' has no config.json")
        return _from_pretrained(str(path), overrides)
    if _file_layout(path) == "meta":
        return _from_meta_checkpoint(path, overrides)
    # A single Hugging Face-format file: stage it with a config in a temporary folder so
    # from_pretrained applies the library's key renaming for older checkpoints.
    config_path = path.parent / "config.json"
    if config_path.exists():
        config = json.loads(config_path.read_text())
    elif overrides:
        config = DINOv3ViTConfig().to_dict()
    else:
        raise FileNotFoundError(
            f"no config.json next to DINOv3 weights file '{path}' and no config_overrides given"
        )
    config.update(overrides)
    config["model_type"] = "dinov3_vit"
    name = "model.safetensors" if path.suffix == ".safetensors" else "pytorch_model.bin"
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "config.json").write_text(json.dumps(config))
        os.symlink(path.resolve(), Path(tmp) / name)
        return _from_pretrained(tmp, {})


def _from_pretrained(folder: str, overrides: dict[str, Any]) -> nn.Module:
    """Loads in float32 (autocast handles mixed precision); fails on any missing weight."""
    from transformers import DINOv3ViTModel

    model, info = DINOv3ViTModel.from_pretrained(
        folder, local_files_only=True, dtype=torch.float32, output_loading_info=True, **overrides
    )
    bad = {k: sorted(map(str, info[k]))[:5] for k in ("missing_keys", "mismatched_keys") if info[k]}
    if bad:
        raise ValueError(
            f"DINOv3 weights in '{folder}' do not match the DINOv3ViTModel architecture: {bad}"
        )
    return model


def _file_layout(path: Path) -> str:
    """``"meta"`` or ``"hf"`` from the key names of a weights file (tensors not read)."""
    from lightning_canon.models.dinov3_checkpoint import checkpoint_layout, read_weights_file

    if path.suffix == ".safetensors":
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            keys = list(f.keys())
    else:
        keys = list(read_weights_file(path))  # memory-mapped: names only cost little
    return checkpoint_layout(keys, path)


def _from_meta_checkpoint(path: Path, overrides: dict[str, Any]) -> nn.Module:
    """Builds ``DINOv3ViTModel`` from a state dict in Meta's original key layout (float32).

    The architecture and the key mapping are checked on a meta-device model first, so a
    mismatched file fails before the full-size model is allocated.
    """
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    from lightning_canon.models.dinov3_checkpoint import meta_config, meta_to_hf, read_weights_file

    state = read_weights_file(path)
    try:
        config = DINOv3ViTConfig(**meta_config(state, overrides))
        with torch.device("meta"):
            skeleton = DINOv3ViTModel(config)
        converted = meta_to_hf(
            state, skeleton.state_dict(), config.hidden_size, bool(config.key_bias)
        )
    except ValueError as err:
        raise ValueError(
            f"DINOv3 weights '{path}' (Meta's original key layout) do not map onto "
            f"DINOv3ViTModel: {err}"
        ) from None
    model = DINOv3ViTModel(config)
    model.load_state_dict(converted, strict=True)
    return model.float().eval()


class _ViTBlock(nn.Module):
    """Pre-norm transformer block with a fused qkv projection."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.dropout = dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        qkv = self.qkv(self.norm1(x)).view(b, n, 3, self.num_heads, d // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, N, d_head)
        p = self.dropout if self.training else 0.0
        attn = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        x = x + self.proj(attn.transpose(1, 2).reshape(b, n, d))
        h = F.dropout(F.gelu(self.fc1(self.norm2(x))), p, self.training)
        return x + self.fc2(h)


class TinyViTBackbone(nn.Module):
    """A small, randomly initialised ViT (pure torch) for CPU demos and tests.

    Patch embedding, learned absolute position table (bilinearly resized when the input grid
    differs from ``image_size / patch_size``), pre-norm blocks with a fused ``qkv`` linear,
    shared final LayerNorm applied to every returned block output (as for DINOv3).

    Args:
        image_size: nominal input side length (sizes the position table).
        patch_size: patch side length in pixels.
        embed_dim: token width (a multiple of ``num_heads``).
        depth: number of blocks (blocks after the last selected layer are not built, so
            every parameter receives a gradient).
        num_heads: attention heads.
        mlp_ratio: MLP hidden width / ``embed_dim``.
        layers: 0-based indices of the blocks whose outputs are returned.
        dropout: attention and MLP dropout.
        lora_rank: if > 0, freeze the ViT and train LoRA adapters on ``lora_targets`` instead
            (by default the whole ViT trains).
        lora_alpha: LoRA alpha.
        lora_dropout: LoRA input dropout.
        lora_targets: linear module names receiving LoRA (the fused ``qkv`` adapts q, k and v).
    """

    def __init__(
        self,
        image_size: int = 64,
        patch_size: int = 8,
        embed_dim: int = 96,
        depth: int = 4,
        num_heads: int = 3,
        mlp_ratio: float = 4.0,
        layers: Sequence[int] = (0, 1, 2, 3),
        dropout: float = 0.0,
        lora_rank: int = 0,
        lora_alpha: float = 8.0,
        lora_dropout: float = 0.1,
        lora_targets: Sequence[str] = ("qkv",),
    ) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} is not a multiple of num_heads {num_heads}")
        self.layers = _check_layers(layers, depth)
        self.patch_size: int = patch_size
        self.grid: int = image_size // patch_size
        self.out_channels: list[int] = [embed_dim] * len(self.layers)
        self.strides: list[int] = [patch_size] * len(self.layers)
        self.normalize = ImageNormalizer()
        self.patch_embed = nn.Conv2d(3, embed_dim, patch_size, stride=patch_size)
        self.pos_embed = nn.Parameter(torch.zeros(1, embed_dim, self.grid, self.grid))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.blocks = nn.ModuleList(
            _ViTBlock(embed_dim, num_heads, mlp_ratio, dropout) for _ in range(max(self.layers) + 1)
        )
        self.norm = nn.LayerNorm(embed_dim)
        self.apply(_init_vit_weights)
        if lora_rank > 0:
            _inject_lora(self, lora_rank, lora_alpha, lora_dropout, lora_targets)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """Extract normed block outputs on the patch grid.

        Args:
            images: (B, 3, H, W) float in [0, 1], H and W multiples of ``patch_size``.

        Returns:
            One (B, embed_dim, H/p, W/p) map per entry of ``layers``.
        """
        _check_images(images, self.patch_size)
        x = self.patch_embed(self.normalize(images))  # (B, D, h, w)
        b, d, h, w = x.shape
        pos = self.pos_embed
        if (h, w) != (self.grid, self.grid):
            pos = F.interpolate(pos, size=(h, w), mode="bilinear", align_corners=False)
        x = (x + pos).flatten(2).transpose(1, 2)  # (B, h*w, D)
        outputs = {}
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in self.layers:
                outputs[i] = self.norm(x).transpose(1, 2).reshape(b, d, h, w)  # (B, D, h, w)
        return [outputs[i] for i in self.layers]


def _init_vit_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


class _ConvBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, stride: int, norm: str = "group") -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
            conv_norm(c_out, norm),
            nn.ReLU(inplace=True),
        )


class ConvBackbone(nn.Module):
    """A small, randomly initialised CNN encoder returning multi-scale maps (CPU demo).

    Stage 0 reaches stride ``first_stride`` through stride-2 3x3 convs; each later stage halves
    the resolution with one stride-2 conv. Every stage then adds ``convs_per_stage`` 3x3 convs
    (conv-GN-ReLU). Together with the UPerNet neck (top-down path) this is a U-Net-like network.

    Args:
        channels: output channels of each stage (one returned map per stage).
        first_stride: stride of stage 0 (a power of two >= 1); stage i has stride
            ``first_stride * 2**i``.
        convs_per_stage: extra stride-1 convs per stage.
        patch_size: the input side must be a multiple of this; defaults to the coarsest stride.
        norm: ``"group"`` or ``"batch"`` (see ``lightning_canon.models.neck.conv_norm``).
    """

    def __init__(
        self,
        channels: Sequence[int] = (32, 64, 128, 256),
        first_stride: int = 4,
        convs_per_stage: int = 1,
        patch_size: int | None = None,
        norm: str = "group",
    ) -> None:
        super().__init__()
        if first_stride < 1 or first_stride & (first_stride - 1):
            raise ValueError(f"first_stride must be a power of two, got {first_stride}")
        channels = [int(c) for c in channels]
        self.out_channels: list[int] = channels
        self.strides: list[int] = [first_stride * 2**i for i in range(len(channels))]
        self.patch_size: int = patch_size or self.strides[-1]
        self.normalize = ImageNormalizer()
        stages = []
        c_prev = 3
        for i, c in enumerate(channels):
            n_down = int(math.log2(first_stride)) if i == 0 else 1
            layers: list[nn.Module] = [
                _ConvBlock(c_prev if j == 0 else c, c, 2, norm) for j in range(n_down)
            ]
            if n_down == 0:
                layers.append(_ConvBlock(c_prev, c, 1, norm))
            layers += [_ConvBlock(c, c, 1, norm) for _ in range(convs_per_stage)]
            stages.append(nn.Sequential(*layers))
            c_prev = c
        self.stages = nn.ModuleList(stages)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """Extract multi-scale maps.

        Args:
            images: (B, 3, H, W) float in [0, 1], H and W multiples of ``patch_size``.

        Returns:
            One (B, channels[i], H/strides[i], W/strides[i]) map per stage.
        """
        _check_images(images, self.patch_size)
        x = self.normalize(images)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats
