"""Output heads: pixel-to-vertex cosine logits and the foreground mask."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from lightning_canon.geometry.vectors import normalize
from lightning_canon.models.neck import conv_gn_relu


class CorrespondenceHead(nn.Module):
    """Cosine similarity between projected pixel and vertex descriptors.

    ``cos[b, m, y, x] = <normalize(W_F F[b, :, y, x]), normalize(W_f f[b, m])>`` in [-1, 1]; the
    correspondence distribution is ``softmax_m(cos / tau)``, with the temperature tau applied
    by the caller (it follows a schedule).

    Args:
        pixel_dim: channels of the pixel features.
        vertex_dim: width of the decoded vertex features.
        embed_dim: descriptor width D'.
    """

    def __init__(self, pixel_dim: int, vertex_dim: int, embed_dim: int = 512) -> None:
        super().__init__()
        self.pixel_proj = nn.Sequential(
            nn.Conv2d(pixel_dim, pixel_dim, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(pixel_dim, embed_dim, 1),
        )
        self.vertex_proj = nn.Linear(vertex_dim, embed_dim)

    def forward(self, pixel_feats: torch.Tensor, vertex_feats: torch.Tensor) -> torch.Tensor:
        """Compute cosine logits.

        Args:
            pixel_feats: (B, C, h, w).
            vertex_feats: (B, M, D).

        Returns:
            (B, M, h, w) cosines in [-1, 1].
        """
        pix = normalize(self.pixel_proj(pixel_feats), dim=1)  # (B, D', h, w)
        ver = F.normalize(self.vertex_proj(vertex_feats), dim=-1)  # (B, M, D')
        return torch.einsum("bmd,bdhw->bmhw", ver, pix)


class MaskHead(nn.Module):
    """Small conv stack predicting one foreground logit per pixel.

    Args:
        in_dim: channels of the pixel features.
        hidden: channels of the hidden 3x3 conv-GN-ReLU layers.
        num_layers: number of hidden layers.
        norm: ``"group"`` or ``"batch"`` (see ``lightning_canon.models.neck.conv_norm``).
    """

    def __init__(
        self, in_dim: int, hidden: int = 128, num_layers: int = 2, norm: str = "group"
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = [
            conv_gn_relu(in_dim if i == 0 else hidden, hidden, 3, norm) for i in range(num_layers)
        ]
        layers.append(nn.Conv2d(hidden if num_layers else in_dim, 1, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, pixel_feats: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) -> (B, h, w) mask logits."""
        return self.net(pixel_feats).squeeze(1)
