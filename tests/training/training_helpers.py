"""Small shared builders for the training tests: cameras around the cube, fake batches."""

from __future__ import annotations

import torch

from lightning_canon.data import schema
from lightning_canon.geometry.rotations import random_rotation


def look_at_cameras(n: int, distance: float = 1.6, generator: torch.Generator | None = None):
    """n cameras on a sphere of radius ``distance`` looking at the origin (OpenCV).

    Returns:
        R (n, 3, 3), t (n, 3) with ``x_cam = R @ x + t``.
    """
    R = random_rotation(n, generator=generator)
    t = torch.tensor([0.0, 0.0, distance]).expand(n, 3).clone()
    return R, t


def intrinsics(n: int, size: int, fov_scale: float = 1.6) -> torch.Tensor:
    """Pinhole K for a square image of side ``size`` (focal ``fov_scale * size``)."""
    K = torch.zeros(n, 3, 3)
    K[:, 0, 0] = K[:, 1, 1] = fov_scale * size
    K[:, 0, 2] = K[:, 1, 2] = size / 2
    K[:, 2, 2] = 1.0
    return K


def fake_batch(B: int = 2, V: int = 2, size: int = 32, seed: int = 0) -> dict:
    """A training batch with random images and cameras looking at the cube."""
    g = torch.Generator().manual_seed(seed)
    R, t = look_at_cameras(B * V, generator=g)
    return {
        schema.BATCH_IMAGE: torch.rand(B, V, 3, size, size, generator=g),
        schema.BATCH_MASK: torch.ones(B, V, size, size),
        schema.BATCH_VALID: torch.ones(B, V, size, size, dtype=torch.bool),
        schema.BATCH_K: intrinsics(B * V, size).view(B, V, 3, 3),
        schema.BATCH_R: R.view(B, V, 3, 3),
        schema.BATCH_T: t.view(B, V, 3),
        schema.BATCH_POINTS: torch.rand(B, 16, 3, generator=g) - 0.5,
        schema.BATCH_CATEGORY: ["car"] * B,
        schema.BATCH_SEQUENCE: [f"seq{i}" for i in range(B)],
    }


def tiny_net(num_vertices: int, backbone: str = "conv"):
    """A very small CanonNet (stride-2 features) for tests."""
    from lightning_canon.models import CanonNet, ConvBackbone, TinyViTBackbone

    if backbone == "conv":
        bb = ConvBackbone(channels=(8, 16), first_stride=2, convs_per_stage=0)
    else:
        bb = TinyViTBackbone(
            image_size=32,
            patch_size=8,
            embed_dim=16,
            depth=2,
            num_heads=2,
            layers=(0, 1, 1, 1),
            lora_rank=2,
        )
    return CanonNet(
        bb,
        num_vertices=num_vertices,
        decoder_channels=16,
        pool_scales=(1, 2),
        mesh_dim=16,
        mesh_depth=1,
        mesh_heads=2,
        mesh_ffn=32,
        dropout=0.0,
        embed_dim=16,
        mask_hidden=8,
    )


def tiny_model_override(**net_args) -> dict:
    """The ``model`` block of a config override that shrinks the network to test size.

    Stacked onto ``configs/demo.yaml`` or ``configs/study.yaml``: a two-stage CNN, a 56-vertex
    cube (n = 4) and narrow heads; ``net_args`` adds or replaces ``CanonNet`` arguments.
    """
    net = {
        "backbone": {
            "class_path": "lightning_canon.models.ConvBackbone",
            "init_args": {"channels": [8, 16], "first_stride": 2},
        },
        "decoder_channels": 16,
        "mesh_dim": 16,
        "mesh_heads": 2,
        "mesh_ffn": 32,
        "embed_dim": 16,
        "mask_hidden": 8,
        **net_args,
    }
    return {"init_args": {"net": {"init_args": net}, "n_per_edge": 4}}
