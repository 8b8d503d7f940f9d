"""CanonNet: backbone -> pyramid + UPerNet -> vertex-query decoder -> correspondence/mask heads."""

from __future__ import annotations

import torch
from torch import nn

from lightning_canon.models.heads import CorrespondenceHead, MaskHead
from lightning_canon.models.mesh_decoder import MeshDecoder
from lightning_canon.models.neck import FeaturePyramid, UPerNetDecoder

_NORM_TYPES = (nn.LayerNorm, nn.GroupNorm, nn.modules.batchnorm._BatchNorm, nn.Embedding)
_DECAY_TYPES = (nn.Linear, nn.modules.conv._ConvNd)


class CanonNet(nn.Module):
    """Per-pixel distribution over the vertices of the canonical mesh, plus a foreground mask.

    The backbone (any module following the interface of ``lightning_canon.models.backbone``:
    ``forward(images in [0, 1]) -> list of maps``, ``out_channels``, ``strides``,
    ``patch_size``) feeds the neck. With ``pyramid="vit"`` its maps (all on the patch grid,
    stride p) become four levels at x4, x2, x1, x0.5 of the patch grid, so the dense features
    have stride p/4 (64x64 for a 256 crop at p=16). With ``pyramid="native"`` (CNNs) the maps
    are used at their own strides and the dense features have the finest stride. ``"auto"``
    picks "vit" when all strides are equal. ``feature_stride`` holds the result: input pixels
    per feature pixel; feature pixel j covers input coordinates [j s, (j + 1) s).

    Args:
        backbone: the image backbone.
        num_vertices: M, vertices of the canonical mesh (sizes the vertex query table);
            ``CanonModule`` passes its mesh's, so configs do not state it.
        decoder_channels: UPerNet channels (the dense feature width C).
        pool_scales: UPerNet pyramid-pooling output sizes.
        pyramid: "vit", "native" or "auto" (see above).
        pyramid_channels: channels of the upsampled ViT pyramid levels; ``None`` keeps the
            backbone width.
        mesh_dim: vertex decoder width.
        mesh_depth: vertex decoder layers.
        mesh_heads: vertex decoder attention heads.
        mesh_ffn: vertex decoder FFN width.
        dropout: vertex decoder dropout (FFN and residual branches).
        attn_dropout: vertex decoder attention-weight dropout.
        embed_dim: correspondence descriptor width.
        mask_hidden: mask head hidden channels.
        norm: normalisation of the decoder's and mask head's convs, ``"group"`` (the paper's
            UPerNet) or ``"batch"`` (trains the small CPU network faster; see
            ``lightning_canon.models.neck.conv_norm``).
    """

    def __init__(
        self,
        backbone: nn.Module,
        num_vertices: int,
        decoder_channels: int = 512,
        pool_scales: tuple[int, ...] = (1, 2, 3, 6),
        pyramid: str = "auto",
        pyramid_channels: int | None = None,
        mesh_dim: int = 512,
        mesh_depth: int = 6,
        mesh_heads: int = 8,
        mesh_ffn: int = 2048,
        dropout: float = 0.1,
        attn_dropout: float = 0.0,
        embed_dim: int = 512,
        mask_hidden: int = 128,
        norm: str = "group",
    ) -> None:
        super().__init__()
        self.backbone = backbone
        strides = [int(s) for s in backbone.strides]
        if pyramid == "auto":
            pyramid = "vit" if len(set(strides)) == 1 else "native"
        if pyramid == "vit":
            if len(set(strides)) != 1:
                raise ValueError(f'pyramid="vit" needs maps on one grid, got strides {strides}')
            if len(strides) != 4:
                raise ValueError(f'pyramid="vit" needs 4 backbone maps, got {len(strides)}')
            self.pyramid: nn.Module = FeaturePyramid(
                backbone.out_channels, (4.0, 2.0, 1.0, 0.5), pyramid_channels
            )
            level_channels = self.pyramid.out_channels
            if strides[0] % 4:
                raise ValueError(f"patch size {strides[0]} is not divisible by 4")
            self.feature_stride: int = strides[0] // 4
        elif pyramid == "native":
            if strides != sorted(strides):
                raise ValueError(f"native pyramid needs maps finest first, got strides {strides}")
            self.pyramid = nn.Identity()
            level_channels = list(backbone.out_channels)
            self.feature_stride = strides[0]
        else:
            raise ValueError(f'pyramid must be "vit", "native" or "auto", got "{pyramid}"')
        self.pyramid_kind = pyramid
        self.num_vertices = num_vertices
        self.decoder = UPerNetDecoder(level_channels, decoder_channels, pool_scales, norm)
        self.mesh_decoder = MeshDecoder(
            num_vertices,
            mesh_dim,
            mesh_depth,
            mesh_heads,
            mesh_ffn,
            dropout,
            decoder_channels,
            attn_dropout,
        )
        self.correspondence_head = CorrespondenceHead(decoder_channels, mesh_dim, embed_dim)
        self.mask_head = MaskHead(decoder_channels, mask_hidden, norm=norm)

    def forward(self, images: torch.Tensor, vertices: torch.Tensor) -> dict[str, torch.Tensor]:
        """Predict correspondences and the mask.

        Args:
            images: (B, 3, H, W) float in [0, 1], H and W multiples of the backbone patch size.
            vertices: (M, 3) canonical-mesh vertices, M == ``num_vertices``.

        Returns:
            dict with (h, w) = (H, W) / ``feature_stride``:
            - ``cos_logits``: (B, M, h, w) cosines in [-1, 1]; divide by tau before softmax.
            - ``mask_logits``: (B, h, w) foreground logits.
            - ``features``: (B, decoder_channels, h, w) dense pixel features.
            - ``vertex_features``: (B, M, mesh_dim) decoded vertex features.
        """
        feats = self.backbone(images)
        if self.pyramid_kind == "vit":
            feats = self.pyramid(feats)
        pixel = self.decoder(feats)  # (B, C, h, w)
        vertex = self.mesh_decoder(pixel, vertices)  # (B, M, D)
        return {
            "cos_logits": self.correspondence_head(pixel, vertex),
            "mask_logits": self.mask_head(pixel),
            "features": pixel,
            "vertex_features": vertex,
        }

    def trainable_parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """``split_parameters(self)``: see there."""
        return split_parameters(self)


def split_parameters(model: nn.Module) -> dict[str, list[nn.Parameter]]:
    """Partition the trainable parameters for the optimiser.

    - ``lora``: LoRA adapter weights (parameter names containing ``lora_``);
    - ``decay``: weights of linear and conv layers;
    - ``no_decay``: biases, norm affine parameters, embedding tables (vertex queries) and free
      parameters such as position tables and class tokens.

    Frozen parameters (``requires_grad=False``) are left out; every trainable parameter is in
    exactly one group.

    Args:
        model: any module.

    Returns:
        dict with keys ``lora``, ``decay``, ``no_decay``, each a list of parameters.
    """
    groups: dict[str, list[nn.Parameter]] = {"lora": [], "decay": [], "no_decay": []}
    seen: set[int] = set()
    for module_name, module in model.named_modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad or id(p) in seen:
                continue
            seen.add(id(p))
            if "lora_" in f"{module_name}.{name}":
                groups["lora"].append(p)
            elif name == "weight" and isinstance(module, _DECAY_TYPES) and p.ndim > 1:
                groups["decay"].append(p)
            else:
                groups["no_decay"].append(p)
    return groups
