"""Vertex-query transformer decoder: one query per canonical-mesh vertex attends to the pixels."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def sine_position_encoding_2d(
    height: int,
    width: int,
    dim: int,
    temperature: float = 10000.0,
    device: torch.device | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """DETR's 2D sine positional encoding of a (height, width) grid.

    Pixel (i, j) has normalised coordinates y = (i + 0.5) / height * 2 pi and
    x = (j + 0.5) / width * 2 pi; the first dim/2 channels encode y, the last dim/2 encode x, each
    as interleaved sin/cos of ``coord / temperature ** (2k / (dim / 2))``.

    Args:
        height: grid rows.
        width: grid columns.
        dim: encoding width, a multiple of 4.
        temperature: frequency base.
        device: output device.
        dtype: output dtype.

    Returns:
        (height * width, dim), row-major over the grid (the order of ``x.flatten(2)``).
    """
    if dim % 4:
        raise ValueError(f"sine position encoding needs dim % 4 == 0, got {dim}")
    half = dim // 2
    y = (torch.arange(height, device=device, dtype=torch.float32) + 0.5) / height * 2 * math.pi
    x = (torch.arange(width, device=device, dtype=torch.float32) + 0.5) / width * 2 * math.pi
    k = torch.arange(half // 2, device=device, dtype=torch.float32)
    freq = temperature ** (2 * k / half)  # (half/2,)

    def encode(c: torch.Tensor) -> torch.Tensor:
        a = c[:, None] / freq  # (n, half/2)
        return torch.stack([a.sin(), a.cos()], dim=-1).flatten(1)  # (n, half)

    pe_y = encode(y)[:, None, :].expand(height, width, half)
    pe_x = encode(x)[None, :, :].expand(height, width, half)
    return torch.cat([pe_y, pe_x], dim=-1).reshape(height * width, dim).to(dtype)


class Attention(nn.Module):
    """Multi-head attention with separate q/k/v projections on scaled_dot_product_attention."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not a multiple of heads {heads}")
        self.heads = heads
        self.dropout = dropout
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """(B, Nq, D), (B, Nk, D), (B, Nk, D) -> (B, Nq, D)."""
        b, nq, d = q.shape

        def split(t: torch.Tensor) -> torch.Tensor:
            return t.view(b, -1, self.heads, d // self.heads).transpose(1, 2)  # (B, h, N, d/h)

        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(
            split(self.q_proj(q)), split(self.k_proj(k)), split(self.v_proj(v)), dropout_p=p
        )
        return self.out_proj(out.transpose(1, 2).reshape(b, nq, d))


class MeshDecoderLayer(nn.Module):
    """Pre-norm DETR decoder layer: self-attention, cross-attention to pixels, FFN.

    Positional encodings are added to queries and keys (not values) at every layer, as in DETR.
    """

    def __init__(
        self, dim: int, heads: int, ffn_dim: int, dropout: float, attn_dropout: float
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.self_attn = Attention(dim, heads, attn_dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.cross_attn = Attention(dim, heads, attn_dropout)
        self.norm3 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_dim, dim)
        )
        self.drop = nn.Dropout(dropout)

    def forward(
        self,
        x: torch.Tensor,
        query_pos: torch.Tensor,
        memory: torch.Tensor,
        memory_pos: torch.Tensor,
    ) -> torch.Tensor:
        """Update the vertex queries.

        Args:
            x: (B, M, D) vertex queries, or (1, M, D) when they are the same for every image
                (the first layer: self-attention then runs once, not B times).
            query_pos: (1 or B, M, D) vertex positional encoding.
            memory: (B, N, D) pixel tokens.
            memory_pos: (1 or B, N, D) pixel positional encoding.

        Returns:
            (B, M, D).
        """
        h = self.norm1(x)
        qk = h + query_pos
        x = x + self.drop(self.self_attn(qk, qk, h))
        x = x.expand(memory.shape[0], -1, -1)  # a shared (1, M, D) input broadcasts to the batch
        h = self.norm2(x)
        x = x + self.drop(self.cross_attn(h + query_pos, memory + memory_pos, memory))
        return x + self.drop(self.ffn(self.norm3(x)))


class MeshDecoder(nn.Module):
    """DETR-style decoder with one learned query per canonical-mesh vertex.

    Queries start as the learned per-vertex embeddings f_j; the vertex positional encoding
    MLP(v_j) (3 -> dim -> dim) is added to the queries and self-attention keys of every layer
    (DETR's query_pos), grounding each query at its vertex. Pixel tokens (a 1x1 projection of the
    pixel features to ``dim`` when the widths differ) get the 2D sine encoding on the keys.
    The canonical mesh is owned by the caller and its vertices are passed at ``forward``;
    ``num_vertices`` (the mesh's M, passed down by ``CanonModule``) sizes the query table and
    must match them.

    Args:
        num_vertices: M, the number of mesh vertices (rows of the query embedding table).
        dim: hidden width D (a multiple of 4 and of ``heads``).
        depth: number of decoder layers.
        heads: attention heads.
        ffn_dim: FFN hidden width.
        dropout: dropout in the FFN and on the residual branches.
        pixel_dim: channels of the pixel features; ``None`` means ``dim``.
        attn_dropout: dropout on the attention weights. 0 by default: the paper states only
            "dropout 0.1", and attention-weight dropout forces PyTorch's unfused attention
            (about 10x slower on CPU for M ~ 600 queries).
    """

    def __init__(
        self,
        num_vertices: int,
        dim: int = 512,
        depth: int = 6,
        heads: int = 8,
        ffn_dim: int = 2048,
        dropout: float = 0.1,
        pixel_dim: int | None = None,
        attn_dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.num_vertices = num_vertices
        self.dim = dim
        self.query_embed = nn.Embedding(num_vertices, dim)
        nn.init.normal_(self.query_embed.weight, std=0.02)
        self.vertex_pos = nn.Sequential(
            nn.Linear(3, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim)
        )
        pixel_dim = pixel_dim or dim
        self.input_proj = nn.Conv2d(pixel_dim, dim, 1) if pixel_dim != dim else nn.Identity()
        self.layers = nn.ModuleList(
            MeshDecoderLayer(dim, heads, ffn_dim, dropout, attn_dropout) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim)

    def forward(self, pixel_feats: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
        """Decode one feature per vertex.

        Args:
            pixel_feats: (B, C, h, w) pixel features.
            vertices: (M, 3) canonical-mesh vertex positions, M == ``num_vertices``.

        Returns:
            (B, M, dim) decoded vertex features.
        """
        if vertices.ndim != 2 or vertices.shape != (self.num_vertices, 3):
            raise ValueError(
                f"expected vertices of shape ({self.num_vertices}, 3), got {tuple(vertices.shape)}"
            )
        # The initial queries do not depend on the image: the first layer's self-attention is
        # computed once on (1, M, D) and broadcast (exact, and 1/depth of its cost saved; in
        # training, that one residual dropout mask is then shared by the batch).
        x = self.query_embed.weight[None]  # (1, M, D)
        if not self.layers:
            # No layer to add the encoding to: the vertex features are the grounded queries
            # themselves, so that nearby vertices start with similar descriptors (a table of
            # independent embeddings learns each of the M classes on its own, far slower).
            # The pixel features are not read at all.
            query_pos = self.vertex_pos(vertices.to(pixel_feats.dtype))[None]  # (1, M, D)
            return self.norm(x + query_pos).expand(pixel_feats.shape[0], -1, -1)
        memory = self.input_proj(pixel_feats)
        _, d, h, w = memory.shape
        memory = memory.flatten(2).transpose(1, 2)  # (B, h*w, D)
        memory_pos = sine_position_encoding_2d(h, w, d, device=memory.device, dtype=memory.dtype)
        memory_pos = memory_pos[None]  # (1, h*w, D)
        query_pos = self.vertex_pos(vertices.to(memory.dtype))[None]  # (1, M, D)
        for layer in self.layers:
            x = layer(x, query_pos, memory, memory_pos)
        return self.norm(x)
