"""Neck: ViT feature pyramid and the UPerNet-style decoder to one dense feature map.

A ViT returns all its maps on the patch grid (stride p); ``FeaturePyramid`` resamples them to
strides p/4, p/2, p, 2p (scales x4, x2, x1, x0.5 of the patch grid). A CNN returns maps already
at several strides and skips the pyramid. ``UPerNetDecoder`` fuses the levels into one map at the
finest level's resolution: for ViT/16 at 256 px, a (B, 512, 64, 64) map (stride 4).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def group_norm(channels: int, max_groups: int = 32, min_group_size: int = 4) -> nn.GroupNorm:
    """GroupNorm for any channel count.

    Uses the largest divisor of ``channels`` that is at most ``max_groups`` and leaves at least
    ``min_group_size`` channels per group (1 group if none does): 512 -> 32 groups, 24 -> 6,
    16 -> 4, 3 -> 1. Several channels per group keep the statistics defined on 1x1 maps.
    """
    groups = max(
        (
            g
            for g in range(1, max_groups + 1)
            if channels % g == 0 and channels // g >= min_group_size
        ),
        default=1,
    )
    return nn.GroupNorm(groups, channels)


NORMS = ("group", "batch")


def conv_norm(channels: int, norm: str = "group") -> nn.Module:
    """The normalisation of a conv block: ``"group"`` (:func:`group_norm`) or ``"batch"``.

    GroupNorm (the paper's neck) is independent of the batch; BatchNorm trains a small CNN from
    scratch markedly faster (the CPU demo), needs batches of several images and, across
    processes, ``Trainer(sync_batchnorm=True)``.
    """
    if norm == "group":
        return group_norm(channels)
    if norm == "batch":
        return nn.BatchNorm2d(channels)
    raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")


def conv_gn_relu(c_in: int, c_out: int, kernel_size: int, norm: str = "group") -> nn.Sequential:
    """Conv (no bias) -> GroupNorm (or BatchNorm, see :func:`conv_norm`) -> ReLU, 'same' padding."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel_size, padding=kernel_size // 2, bias=False),
        conv_norm(c_out, norm),
        nn.ReLU(inplace=True),
    )


class FeaturePyramid(nn.Module):
    """Resample same-resolution ViT maps to a multi-scale pyramid (ViTDet/BEiT style).

    Level i is scaled by ``scales[i]``: a power of two > 1 uses that many stride-2 transposed
    convs (GroupNorm + GELU between them), 1 is the identity, < 1 is max pooling.

    Args:
        in_channels: channels of each input map (one per scale).
        scales: resampling factor of each level, relative to the patch grid.
        channels: output channels of the upsampled levels; ``None`` keeps the input channels
            (identity and pooled levels always keep theirs).
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        scales: Sequence[float] = (4.0, 2.0, 1.0, 0.5),
        channels: int | None = None,
    ) -> None:
        super().__init__()
        if len(in_channels) != len(scales):
            raise ValueError(f"{len(in_channels)} input maps but {len(scales)} scales")
        self.scales = [float(s) for s in scales]
        self.out_channels: list[int] = []
        levels = []
        for c, s in zip(in_channels, self.scales, strict=True):
            n = math.log2(s)
            if n != round(n):
                raise ValueError(f"scale {s} is not a power of two")
            n = int(round(n))
            if n > 0:
                c_out = channels or c
                layers: list[nn.Module] = []
                for j in range(n):
                    if j > 0:
                        layers += [group_norm(c_out), nn.GELU()]
                    layers.append(nn.ConvTranspose2d(c if j == 0 else c_out, c_out, 2, stride=2))
                levels.append(nn.Sequential(*layers))
                self.out_channels.append(c_out)
            elif n == 0:
                levels.append(nn.Identity())
                self.out_channels.append(c)
            else:
                levels.append(nn.MaxPool2d(2**-n))
                self.out_channels.append(c)
        self.levels = nn.ModuleList(levels)

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """Build the pyramid.

        Args:
            feats: maps (B, C_i, h, w) on the patch grid.

        Returns:
            Maps (B, out_channels[i], h * scales[i], w * scales[i]).
        """
        if len(feats) != len(self.levels):
            raise ValueError(f"expected {len(self.levels)} maps, got {len(feats)}")
        return [level(f) for level, f in zip(self.levels, feats, strict=True)]


class PyramidPooling(nn.Module):
    """PSPNet pyramid pooling: average-pool to each scale, 1x1 conv-GN-ReLU, upsample back."""

    def __init__(
        self, in_channels: int, channels: int, pool_scales: Sequence[int], norm: str = "group"
    ) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            nn.Sequential(nn.AdaptiveAvgPool2d(s), conv_gn_relu(in_channels, channels, 1, norm))
            for s in pool_scales
        )

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, C_in, h, w) -> list of (B, channels, h, w), one per pool scale."""
        size = x.shape[-2:]
        return [
            F.interpolate(branch(x), size=size, mode="bilinear", align_corners=False)
            for branch in self.branches
        ]


class UPerNetDecoder(nn.Module):
    """UPerNet decoder: PPM on the coarsest level, FPN top-down fusion, concat, 3x3 conv.

    Levels are ordered finest first. Lateral 1x1 conv-GN-ReLU on all levels but the coarsest,
    which goes through the pyramid pooling module and a 3x3 bottleneck instead; top-down sum
    (bilinear upsampling); 3x3 conv-GN-ReLU on every fused level but the coarsest; all levels
    upsampled to the finest, concatenated, fused by a 3x3 conv-GN-ReLU.

    Args:
        in_channels: channels of each input level, finest first.
        channels: channels of every internal map and of the output.
        pool_scales: output sizes of the pyramid pooling branches.
        norm: ``"group"`` (paper) or ``"batch"``, see :func:`conv_norm`.
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        channels: int = 512,
        pool_scales: Sequence[int] = (1, 2, 3, 6),
        norm: str = "group",
    ) -> None:
        super().__init__()
        in_channels = [int(c) for c in in_channels]
        self.out_channels = channels
        self.ppm = PyramidPooling(in_channels[-1], channels, pool_scales, norm)
        self.ppm_bottleneck = conv_gn_relu(
            in_channels[-1] + len(pool_scales) * channels, channels, 3, norm
        )
        self.laterals = nn.ModuleList(conv_gn_relu(c, channels, 1, norm) for c in in_channels[:-1])
        self.fpn_convs = nn.ModuleList(
            conv_gn_relu(channels, channels, 3, norm) for _ in in_channels[:-1]
        )
        self.fuse = conv_gn_relu(len(in_channels) * channels, channels, 3, norm)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        """Fuse the pyramid.

        Args:
            feats: maps (B, in_channels[i], h_i, w_i), finest first.

        Returns:
            (B, channels, h_0, w_0).
        """
        if len(feats) != len(self.laterals) + 1:
            raise ValueError(f"expected {len(self.laterals) + 1} levels, got {len(feats)}")
        top = feats[-1]
        top = self.ppm_bottleneck(torch.cat([top, *self.ppm(top)], dim=1))
        fused = [lateral(f) for lateral, f in zip(self.laterals, feats[:-1], strict=True)] + [top]
        for i in range(len(fused) - 1, 0, -1):
            fused[i - 1] = fused[i - 1] + F.interpolate(
                fused[i], size=fused[i - 1].shape[-2:], mode="bilinear", align_corners=False
            )
        outs = [conv(f) for conv, f in zip(self.fpn_convs, fused[:-1], strict=True)] + [fused[-1]]
        size = outs[0].shape[-2:]
        outs = [outs[0]] + [
            F.interpolate(o, size=size, mode="bilinear", align_corners=False) for o in outs[1:]
        ]
        return self.fuse(torch.cat(outs, dim=1))  # (B, channels, h_0, w_0)
