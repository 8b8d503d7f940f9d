"""DINOv3 ViT weights in the original (Meta) key layout, mapped onto the Hugging Face model.

Meta's released ViT checkpoints (``dinov3_vitl16_pretrain_lvd1689m-8aa4cbdd.pth`` and its
siblings: a plain state dict of ``DinoVisionTransformer``) hold the same weights as the Hugging
Face port ``DINOv3ViTModel`` under other names and, in two places, other shapes:

=======================================  ==================================================
original                                 Hugging Face
=======================================  ==================================================
``cls_token`` (1, 1, D)                  ``embeddings.cls_token``
``storage_tokens`` (1, R, D)             ``embeddings.register_tokens``
``mask_token`` (1, D)                    ``embeddings.mask_token`` (1, 1, D)
``patch_embed.proj.{weight,bias}``       ``embeddings.patch_embeddings.{weight,bias}``
``rope_embed.periods`` (D_h / 4)         none: recomputed as ``rope_theta ** (4 k / D_h)``
``blocks.i.norm{1,2}``                   ``layer.i.norm{1,2}``
``blocks.i.attn.qkv.weight`` (3D, D)     ``attention.{q,k,v}_proj.weight``: row thirds, in order
``blocks.i.attn.qkv.bias`` (3D)          ``attention.{q,k,v}_proj.bias``, times ``bias_mask``
``blocks.i.attn.proj``                   ``attention.o_proj``
``blocks.i.ls{1,2}.gamma``               ``layer_scale{1,2}.lambda1``
``blocks.i.mlp.fc1`` / ``fc2``           ``mlp.up_proj`` / ``mlp.down_proj``
``blocks.i.mlp.w1`` / ``w2`` / ``w3``    ``mlp.gate_proj`` / ``up_proj`` / ``down_proj`` (SwiGLU)
``norm``                                 ``norm``
``cls_norm``, ``local_cls_norm``         dropped: they normalise only CLS and register tokens
=======================================  ==================================================

The fused qkv bias of the released models is masked: the forward uses ``bias * bias_mask`` with
the mask zero on the key third, so the key projection has no bias (``key_bias=False``). The
mapping multiplies the mask in and keeps a key bias only where the product is non-zero.

The architecture is read off the tensors: width, depth, patch size, input channels, register
tokens, MLP width and kind, which biases exist, whether blocks have layer scale (without it the
port's ``lambda1`` are set to one, the identity). The head count follows from the RoPE periods
(``D_h = 4 * len(periods)``) and so does ``rope_theta``. Two settings are not in the file: the
LayerNorm epsilon (1e-5 in every released ViT, the port's default) and RoPE's training-time
coordinate augmentation; ``config_overrides`` sets either.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import torch

# A few names each layout always has, for detection and for the error when neither fits.
META_MARKERS = ("cls_token", "patch_embed.proj.weight", "blocks.0.attn.qkv.weight", "norm.weight")
HF_MARKERS = (
    "embeddings.cls_token",
    "embeddings.patch_embeddings.weight",
    "layer.0.attention.q_proj.weight",
    "norm.weight",
)
_META_BLOCK = re.compile(r"blocks\.(\d+)\.(.+)")
_HF_LAYER = re.compile(r"(model\.)?layer\.\d+\.")
# Per-block names: original suffix -> Hugging Face suffix (the qkv and layer scale are special).
_META_BLOCK_NAMES = {
    "norm1.weight": "norm1.weight",
    "norm1.bias": "norm1.bias",
    "norm2.weight": "norm2.weight",
    "norm2.bias": "norm2.bias",
    "attn.proj.weight": "attention.o_proj.weight",
    "attn.proj.bias": "attention.o_proj.bias",
    "ls1.gamma": "layer_scale1.lambda1",
    "ls2.gamma": "layer_scale2.lambda1",
    "mlp.fc1.weight": "mlp.up_proj.weight",
    "mlp.fc1.bias": "mlp.up_proj.bias",
    "mlp.fc2.weight": "mlp.down_proj.weight",
    "mlp.fc2.bias": "mlp.down_proj.bias",
    "mlp.w1.weight": "mlp.gate_proj.weight",
    "mlp.w1.bias": "mlp.gate_proj.bias",
    "mlp.w2.weight": "mlp.up_proj.weight",
    "mlp.w2.bias": "mlp.up_proj.bias",
    "mlp.w3.weight": "mlp.down_proj.weight",
    "mlp.w3.bias": "mlp.down_proj.bias",
}
_META_TOP_NAMES = {
    "cls_token": "embeddings.cls_token",
    "storage_tokens": "embeddings.register_tokens",
    "patch_embed.proj.weight": "embeddings.patch_embeddings.weight",
    "patch_embed.proj.bias": "embeddings.patch_embeddings.bias",
    "norm.weight": "norm.weight",
    "norm.bias": "norm.bias",
}
_META_DROPPED = re.compile(r"(cls_norm|local_cls_norm)\.(weight|bias)")


def _few(names: Iterable[str], n: int = 5) -> list[str]:
    return sorted(names)[:n]


def read_weights_file(path: Path) -> dict[str, torch.Tensor]:
    """A state dict from a ``.safetensors`` file or a tensors-only ``torch.save`` file.

    ``torch.save`` files are memory-mapped where their format allows, so reading one only to
    look at its key names costs little.

    Raises:
        ValueError: the file holds anything but a flat mapping of names to tensors.
    """
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError:  # files in the legacy (non-zip) format cannot be memory-mapped
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch's messages run over many lines; the type says enough
        raise ValueError(
            f"DINOv3 weights file '{path}' is not a tensors-only state dict (torch.load with "
            f"weights_only=True failed: {type(err).__name__})"
        ) from None
    if not isinstance(state, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise ValueError(
            f"DINOv3 weights file '{path}' is not a flat state dict of named tensors "
            f"(got {type(state).__name__})"
        )
    return dict(state)


def checkpoint_layout(keys: Iterable[str], path: Path) -> Literal["meta", "hf"]:
    """Which key layout a DINOv3 ViT state dict uses.

    Returns:
        ``"meta"`` for Meta's original names (``patch_embed.proj``, ``blocks.i.attn.qkv``),
        ``"hf"`` for the Hugging Face port's (``embeddings.*``, ``[model.]layer.i.*``).

    Raises:
        ValueError: neither (one line naming a few expected and a few found keys).
    """
    keys = set(keys)
    if "patch_embed.proj.weight" in keys and any(_META_BLOCK.match(k) for k in keys):
        return "meta"
    if any(k.startswith("embeddings.") for k in keys) and any(_HF_LAYER.match(k) for k in keys):
        return "hf"
    missing = [k for k in META_MARKERS + HF_MARKERS if k not in keys]
    raise ValueError(
        f"DINOv3 weights file '{path}' has neither Meta's original key layout nor the Hugging "
        f"Face one: missing {_few(dict.fromkeys(missing), 8)}, unexpected "
        f"{_few(keys - set(META_MARKERS) - set(HF_MARKERS))} ({len(keys)} keys in all)"
    )


def _rope_head_dim_and_theta(
    periods: torch.Tensor, hidden: int, overrides: Mapping[str, Any]
) -> tuple[int, float]:
    """Head width and RoPE base from Meta's ``periods`` = ``theta ** (4 k / D_h)``, k < D_h/4."""
    if "num_attention_heads" in overrides:
        head_dim = hidden // int(overrides["num_attention_heads"])
    else:
        head_dim = 4 * periods.numel()
    p = periods.double()
    if "rope_theta" in overrides:
        theta = float(overrides["rope_theta"])
    elif p.numel() >= 2:
        theta = float(f"{float(p[1] ** (head_dim / 4)):.6g}")
    else:
        theta = 100.0  # one period (D_h = 4) is 1 for every base; the released models use 100
    expected = theta ** (4 * torch.arange(head_dim // 4, dtype=torch.float64) / head_dim)
    # bf16-saved periods carry ~0.4% rounding.
    if p.shape != expected.shape or not torch.allclose(p, expected, rtol=1e-2):
        raise ValueError(
            f"rope_embed.periods ({p.numel()} values) are not rope_theta ** (4k / head_dim) for "
            f"head_dim {head_dim}: a min/max-period RoPE has no DINOv3ViTConfig equivalent"
        )
    return head_dim, theta


def meta_config(state: Mapping[str, torch.Tensor], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``DINOv3ViTConfig`` fields read off a Meta-layout state dict, then ``overrides`` applied.

    Raises:
        ValueError: a tensor the architecture is read from is missing or inconsistent.
    """
    needed = ("cls_token", "patch_embed.proj.weight", "blocks.0.attn.qkv.weight")
    absent = [k for k in needed if k not in state]
    if absent:
        raise ValueError(f"missing {absent}")
    hidden = int(state["cls_token"].shape[-1])
    depth = 1 + max(int(m.group(1)) for k in state if (m := _META_BLOCK.match(k)))
    patch = state["patch_embed.proj.weight"]  # (D, C, p, p)
    gated = "blocks.0.mlp.w1.weight" in state
    mlp_in = state["blocks.0.mlp.w1.weight" if gated else "blocks.0.mlp.fc1.weight"]
    has_qkv_bias = "blocks.0.attn.qkv.bias" in state
    key_bias = has_qkv_bias and any(
        bool(_effective_qkv_bias(state, i, hidden)[hidden : 2 * hidden].any()) for i in range(depth)
    )
    config: dict[str, Any] = {
        "hidden_size": hidden,
        "num_hidden_layers": depth,
        "patch_size": int(patch.shape[-1]),
        "num_channels": int(patch.shape[1]),
        "num_register_tokens": int(state["storage_tokens"].shape[1])
        if "storage_tokens" in state
        else 0,
        "intermediate_size": int(mlp_in.shape[0]),
        "use_gated_mlp": gated,
        "hidden_act": "silu" if gated else "gelu",
        "query_bias": has_qkv_bias,
        "key_bias": key_bias,
        "value_bias": has_qkv_bias,
        "proj_bias": "blocks.0.attn.proj.bias" in state,
        "mlp_bias": f"blocks.0.mlp.{'w1' if gated else 'fc1'}.bias" in state,
    }
    if "rope_embed.periods" in state:
        head_dim, theta = _rope_head_dim_and_theta(state["rope_embed.periods"], hidden, overrides)
        if hidden % head_dim:
            raise ValueError(f"width {hidden} is not a multiple of the RoPE head width {head_dim}")
        config["num_attention_heads"] = hidden // head_dim
        config["rope_theta"] = theta
    elif "num_attention_heads" not in overrides:
        raise ValueError(
            "no rope_embed.periods to read the head count from: set num_attention_heads"
        )
    config.update(overrides)
    return config


def _effective_qkv_bias(state: Mapping[str, torch.Tensor], block: int, hidden: int) -> torch.Tensor:
    """``qkv.bias * qkv.bias_mask`` (the bias Meta's forward adds), (3D,)."""
    bias = state[f"blocks.{block}.attn.qkv.bias"].double()
    mask = state.get(f"blocks.{block}.attn.qkv.bias_mask")
    if mask is None:
        return bias
    if torch.isnan(mask).any():
        raise ValueError(f"blocks.{block}.attn.qkv.bias_mask holds NaN (never initialised)")
    return bias * mask.double()


def meta_to_hf(
    state: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    hidden: int,
    key_bias: bool,
) -> dict[str, torch.Tensor]:
    """Rename and reshape a Meta-layout state dict into the Hugging Face model's own names.

    Args:
        state: Meta-layout state dict.
        target: the model's ``state_dict()`` (its names and shapes; a meta-device model will do).
        hidden: model width D (the qkv rows split at D and 2D).
        key_bias: whether the model has a key-projection bias.

    Returns:
        A float32 state dict with exactly the keys of ``target``.

    Raises:
        ValueError: keys that map to nothing, model keys left unfilled, or shape mismatches
            (one line, a few of each).
    """
    out: dict[str, torch.Tensor] = {}
    unexpected: list[str] = []
    fused: dict[str, tuple[int, ...]] = {}  # qkv tensors whose rows are not 3 * D

    def put(name: str, value: torch.Tensor) -> None:
        # transformers 5 nests the blocks under "model."; 4.x checkpoints do not.
        if name not in target and f"model.{name}" in target:
            name = f"model.{name}"
        out[name] = value.float()

    for key, value in state.items():
        if key in _META_TOP_NAMES:
            put(_META_TOP_NAMES[key], value)
        elif key == "mask_token":
            put("embeddings.mask_token", value.reshape(1, 1, -1))  # (1, D) -> (1, 1, D)
        elif key == "rope_embed.periods" or _META_DROPPED.fullmatch(key):
            continue  # periods were checked by meta_config; the CLS norms are unused here
        elif m := _META_BLOCK.fullmatch(key):
            i, rest = int(m.group(1)), m.group(2)
            prefix = f"layer.{i}."
            if rest in ("attn.qkv.weight", "attn.qkv.bias") and value.shape[0] != 3 * hidden:
                fused[key] = tuple(value.shape)
            elif rest == "attn.qkv.weight":
                for part, rows in zip("qkv", value.split(hidden, dim=0), strict=True):
                    put(f"{prefix}attention.{part}_proj.weight", rows)  # (D, D) each
            elif rest == "attn.qkv.bias":
                q, k, v = _effective_qkv_bias(state, i, hidden).split(hidden)
                put(f"{prefix}attention.q_proj.bias", q)
                put(f"{prefix}attention.v_proj.bias", v)
                if key_bias:
                    put(f"{prefix}attention.k_proj.bias", k)
            elif rest == "attn.qkv.bias_mask":
                continue  # multiplied into the bias above
            elif rest in _META_BLOCK_NAMES:
                put(prefix + _META_BLOCK_NAMES[rest], value)
            else:
                unexpected.append(key)
        else:
            unexpected.append(key)
    if not any(".ls1." in k or ".ls2." in k for k in state):
        # Blocks without layer scale: the port always scales, so scale by one.
        for name, value in target.items():
            if name.endswith(".lambda1") and name not in out:
                out[name] = torch.ones(value.shape)
    missing = [k for k in target if k not in out]
    extra = [k for k in out if k not in target]
    mismatched: dict[str, Any] = {
        k: (tuple(out[k].shape), tuple(target[k].shape))
        for k in out
        if k in target and out[k].shape != target[k].shape
    }
    mismatched.update({k: (shape, f"3 x {hidden} rows") for k, shape in fused.items()})
    if unexpected or missing or extra or mismatched:
        raise ValueError(
            f"missing {_few(missing)}, unexpected {_few(unexpected + extra)}, "
            f"mismatched (file, model) {dict(list(sorted(mismatched.items()))[:5])}"
        )
    return out
