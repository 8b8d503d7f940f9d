"""Per-sequence alignment: the rotation from each sequence's SfM frame to the cube frame.

docs/design.md section 7. For every visible pixel u of view k of sequence g, the cube rendered
under the (normalised, PCA-aligned) SfM camera gives a point ``x_seq`` and the network's
correspondence
distribution ``p = softmax_m(cos_m / tau)`` gives a matched direction in the cube frame:

    v       = normalize(x_seq)
    v_match = normalize(sum_m p_m normalize(V_m))
    w       = (1 - H(p) / log M)^2        (0 where the render or the crop is invalid)

One rotation per sequence, jointly over its K views, solves
``R_cube_seq = argmin_R sum_u w_u |v_match_u - R v_u|^2`` (weighted Wahba, optionally inside
RANSAC), all sequences of the batch at once. The aligned camera is
``R_cam_cube = R_cam_seq @ R_cube_seq^T`` with the translation unchanged, because
``x_cube = R_cube_seq @ x_seq`` and the cube is centred at the origin of both frames.

Everything here runs without gradient and in fp32 (autocast disabled), whatever the trainer's
precision.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from lightning_canon.geometry.rotations import geodesic_deg
from lightning_canon.geometry.wahba import ransac_wahba, weighted_wahba
from lightning_canon.losses.correspondence import SoftmaxSummary, softmax_summary

__all__ = [
    "STRATEGIES",
    "AlignmentResult",
    "SequenceAligner",
    "aligned_cameras",
    "correspondence_statistics",
    "valid_on_grid",
]

STRATEGIES = ("ransac", "wahba", "none")


class AlignmentResult(NamedTuple):
    """Output of :class:`SequenceAligner`.

    Attributes:
        R_cube_seq: (G, 3, 3) rotations, ``x_cube = R_cube_seq @ x_seq``.
        inlier_ratio: (G,) weighted fraction of pairs with ``angle(R v, v_match) < inlier_deg``.
        align_cos: (G,) weighted mean of ``<R v, v_match>``.
        angle_deg: (G,) geodesic angle of ``R_cube_seq`` from the identity (the PCA frame).
        ok: (G,) bool, whether the solver found a rotation (identity otherwise).
        entropy: (G, K, h, w) normalised entropy ``H(p) / log M`` of every pixel.
        weights: (G, K, h, w) the pair weights used.
    """

    R_cube_seq: Tensor
    inlier_ratio: Tensor
    align_cos: Tensor
    angle_deg: Tensor
    ok: Tensor
    entropy: Tensor
    weights: Tensor


def valid_on_grid(valid: Tensor, size: tuple[int, int], threshold: float = 0.5) -> Tensor:
    """Downsample a crop-validity mask to the feature grid.

    A feature pixel is valid when at least ``threshold`` of the image pixels it covers are.

    Args:
        valid: (N, H, W) bool or float validity of the crop pixels.
        size: (h, w) of the feature grid.
        threshold: least valid fraction.

    Returns:
        (N, h, w) bool.
    """
    if valid.ndim != 3:
        raise ValueError(f"valid must be (N, H, W), got {tuple(valid.shape)}")
    x = valid.float()[:, None]
    if tuple(x.shape[-2:]) == tuple(size):
        return x[:, 0] > 0.5
    return F.adaptive_avg_pool2d(x, size)[:, 0] >= threshold


def correspondence_statistics(
    cos_logits: Tensor,
    tau: float | Tensor,
    vertices: Tensor,
    summary: SoftmaxSummary | None = None,
) -> tuple[Tensor, Tensor]:
    """Matched directions and normalised entropies of the correspondence distributions.

    ``v_match = normalize(sum_m p_m normalize(V_m))`` and ``H(p) / log M`` with
    ``p = softmax_m(cos / tau)``, computed in fp32
    (:func:`~lightning_canon.losses.softmax_summary`).

    Args:
        cos_logits: (..., M, h, w) cosine logits.
        tau: softmax temperature.
        vertices: (M, 3) canonical-mesh vertices.
        summary: the :class:`~lightning_canon.losses.SoftmaxSummary` of the logits flattened to
            (-1, M, h, w), with directions, when the caller has it already (the training step
            shares the one of its loss); computed here otherwise.

    Returns:
        ``(v_match (..., h, w, 3), entropy (..., h, w))``.
    """
    M = vertices.shape[0]
    if cos_logits.shape[-3] != M:
        raise ValueError(f"cos_logits has {cos_logits.shape[-3]} vertices, the mesh has {M}")
    lead, pixels = cos_logits.shape[:-3], cos_logits.shape[-2:]
    if summary is None:
        summary = softmax_summary(cos_logits.reshape(-1, M, *pixels), tau, vertices)
    elif summary.direction is None or summary.entropy.numel() != math.prod(lead + pixels):
        raise ValueError("summary must hold the directions of every pixel of cos_logits")
    v_match = summary.direction.reshape(*lead, *pixels, 3)
    return v_match, summary.entropy.reshape(*lead, *pixels)


def aligned_cameras(R_cam_seq: Tensor, R_cube_seq: Tensor) -> Tensor:
    """``R_cam_cube = R_cam_seq @ R_cube_seq^T`` for every view of every sequence.

    Args:
        R_cam_seq: (G, K, 3, 3) sequence-to-camera rotations.
        R_cube_seq: (G, 3, 3) sequence-to-cube rotations.

    Returns:
        (G, K, 3, 3) cube-to-camera rotations (translations are unchanged).
    """
    return R_cam_seq @ R_cube_seq[:, None].transpose(-1, -2)


class SequenceAligner:
    """Estimates ``R_cube_seq`` for every sequence of a batch from the network's predictions.

    A plain component (not a Callback): :class:`~lightning_canon.training.module.CanonModule`
    calls it inside ``training_step``, between the forward pass and the loss.

    Args:
        strategy: ``"ransac"`` (robust weighted Wahba, docs/design.md section 7), ``"wahba"`` (one
        weighted
            Kabsch/SVD solve over all pairs) or ``"none"`` (identity: the PCA frame only).
        iterations: RANSAC hypotheses per sequence.
        sample_size: points per hypothesis.
        inlier_deg: inlier threshold on ``angle(R v, v_match)``, degrees (also used for the
            logged inlier ratio of every strategy).
        refine_steps: RANSAC local refinement refits.
        seed: base seed of the hypothesis draws; the draw of step s uses ``seed + s``, so a
            resumed run draws what an uninterrupted one would.
        start_step: training steps during which every sequence keeps its initial frame (the
            identity, i.e. the PCA frame when the data are PCA-aligned) whatever the strategy;
            the estimated alignment takes over from this step on. The paper initialises each
            sequence's alignment by PCA and lets the network's predictions *refine* it; from
            step 0 a global solver starts from an untrained network's predictions instead
            (on the synthetic demo the delay of 200 steps measured +4.8 points of Acc@30, one
            seed each: docs/study.md).
    """

    def __init__(
        self,
        strategy: str = "ransac",
        iterations: int = 100,
        sample_size: int = 4,
        inlier_deg: float = 25.0,
        refine_steps: int = 3,
        seed: int = 0,
        start_step: int = 0,
    ) -> None:
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        self.strategy = strategy
        self.iterations = int(iterations)
        self.sample_size = int(sample_size)
        self.inlier_deg = float(inlier_deg)
        self.refine_steps = int(refine_steps)
        self.seed = int(seed)
        if start_step < 0:
            raise ValueError(f"start_step must be >= 0, got {start_step}")
        self.start_step = int(start_step)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(strategy={self.strategy!r}, iterations={self.iterations}, "
            f"sample_size={self.sample_size}, inlier_deg={self.inlier_deg}, "
            f"refine_steps={self.refine_steps}, seed={self.seed}, start_step={self.start_step})"
        )

    @property
    def is_identity(self) -> bool:
        """True for ``strategy="none"``: the aligned cameras are the SfM cameras."""
        return self.strategy == "none"

    def keeps_identity(self, step: int) -> bool:
        """True when step ``step`` returns the identity (``"none"``, or before ``start_step``)."""
        return self.is_identity or step < self.start_step

    @torch.no_grad()
    def __call__(
        self,
        cos_logits: Tensor,
        tau: float | Tensor,
        vertices: Tensor,
        points_seq: Tensor,
        visible: Tensor,
        step: int = 0,
        summary: SoftmaxSummary | None = None,
    ) -> AlignmentResult:
        """Align every sequence.

        Args:
            cos_logits: (G, K, M, h, w) cosine logits of the K views of G sequences.
            tau: softmax temperature.
            vertices: (M, 3) canonical-mesh vertices.
            points_seq: (G, K, h, w, 3) cube surface points rendered under the SfM cameras at
                feature resolution, in the sequence frame.
            visible: (G, K, h, w) bool, pixels where that render is visible AND the crop is
                valid.
            step: training step (seeds the RANSAC draws; before ``start_step`` the identity).
            summary: optional softmax summary of the (G * K, M, h, w) logits, with directions,
                already computed by the caller (see :func:`correspondence_statistics`).

        Returns:
            An :class:`AlignmentResult`.
        """
        if cos_logits.ndim != 5:
            raise ValueError(f"cos_logits must be (G, K, M, h, w), got {tuple(cos_logits.shape)}")
        G, K, _, h, w = cos_logits.shape
        if points_seq.shape != (G, K, h, w, 3) or visible.shape != (G, K, h, w):
            raise ValueError(
                f"points_seq must be {(G, K, h, w, 3)} and visible {(G, K, h, w)}, got "
                f"{tuple(points_seq.shape)} and {tuple(visible.shape)}"
            )
        device = cos_logits.device
        with torch.autocast(device_type=device.type, enabled=False):
            v_match, entropy = correspondence_statistics(cos_logits, tau, vertices, summary)
            weights = (1.0 - entropy).clamp_min(0.0).square() * visible.float()  # (G, K, h, w)
            src = F.normalize(points_seq.float(), dim=-1).reshape(G, K * h * w, 3)
            dst = v_match.reshape(G, K * h * w, 3)
            flat_w = weights.reshape(G, K * h * w)
            eye = torch.eye(3, device=device).expand(G, 3, 3)
            if self.keeps_identity(step):
                R, ok = eye.clone(), torch.ones(G, dtype=torch.bool, device=device)
            elif self.strategy == "wahba":
                R, ok = weighted_wahba(src, dst, flat_w)
            else:
                generator = torch.Generator(device=device)
                generator.manual_seed(self.seed + int(step))
                res = ransac_wahba(
                    src,
                    dst,
                    flat_w,
                    iterations=self.iterations,
                    sample_size=self.sample_size,
                    inlier_deg=self.inlier_deg,
                    refine_steps=self.refine_steps,
                    generator=generator,
                )
                R, ok = res.R, res.ok
            R = torch.where(ok[:, None, None], R, eye).float()
            cos = (dst * (src @ R.transpose(-1, -2))).sum(-1)  # (G, N): <R v, v_match>
            total = flat_w.sum(-1).clamp_min(1e-12)
            inlier = (cos > math.cos(math.radians(self.inlier_deg))).float()
            inlier_ratio = (flat_w * inlier).sum(-1) / total
            align_cos = (flat_w * cos).sum(-1) / total
            angle = geodesic_deg(R, eye)
        return AlignmentResult(R, inlier_ratio, align_cos, angle, ok, entropy, weights)
