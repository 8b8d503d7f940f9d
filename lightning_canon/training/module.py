"""CanonModule: the LightningModule that trains pixel -> cube-vertex correspondences.

One training step (docs/design.md sections 7 and 8), for a batch of B sequence groups of K views:

1. flatten the B*K crops, run the network: cosine logits (B*K, M, h, w) and mask logits;
2. render the canonical mesh under the SfM cameras at feature resolution (``K`` scaled to
   the grid: ``f / s``, ``c / s``), align every sequence (:class:`SequenceAligner`, no
   gradient, fp32): ``x_cube = R_cube_seq @ x_seq``;
3. re-render under the aligned cameras ``R_cam_cube = R_cam_seq @ R_cube_seq^T`` (same t);
   the target vertex per pixel is ``nearest_vertex`` of the rendered point;
4. loss = ``corr_weight * CE(cos / tau)`` + ``mask_weight * (weighted BCE + Dice)``.

Inference (:meth:`CanonModule.predict_pose`): per-pixel argmax vertex (or expected point)
inside the predicted mask, PnP + RANSAC at the feature grid.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Protocol

import torch
from lightning.pytorch import LightningModule
from lightning.pytorch.plugins.precision import MixedPrecision, Precision
from lightning.pytorch.trainer.states import TrainerFn
from lightning.pytorch.utilities import GradClipAlgorithmType, rank_zero_warn
from torch import Tensor, nn

from lightning_canon.data import schema
from lightning_canon.geometry.mesh import build_canonical_mesh, nearest_vertex
from lightning_canon.geometry.pnp import (
    feature_grid_intrinsics,
    grid_pixel_centers,
    solve_pnp_batch,
)
from lightning_canon.geometry.rasterize import rasterize, render_box
from lightning_canon.geometry.rotations import project_to_so3
from lightning_canon.losses import (
    SoftmaxSummary,
    correspondence_loss,
    mask_loss,
    masked_image_mean,
    softmax_summary,
)
from lightning_canon.models.network import split_parameters
from lightning_canon.training.alignment import (
    SequenceAligner,
    aligned_cameras,
    valid_on_grid,
)
from lightning_canon.training.callbacks import temperature_at

__all__ = ["READOUTS", "CanonModule", "NetForMesh", "cosine_lr_factor"]

READOUTS = ("argmax", "expected")


class NetForMesh(Protocol):
    """Builds the network for a mesh of ``num_vertices`` vertices (a class such as ``CanonNet``).

    In a config, ``net`` is the network's ``class_path`` and ``init_args`` without
    ``num_vertices``: the module builds its mesh first and passes the mesh's vertex count.
    """

    def __call__(self, *, num_vertices: int) -> nn.Module: ...  # noqa: D102


def _loss_scaled(plugin: Precision) -> bool:
    """Whether a precision plugin multiplies the loss by a scale (float16's ``GradScaler``)."""
    return getattr(plugin, "scaler", None) is not None


def cosine_lr_factor(step: int, total_steps: int, min_ratio: float, warmup_steps: int = 0) -> float:
    """Learning-rate multiplier: linear warm-up, then cosine from 1 to ``min_ratio``.

    Args:
        step: optimiser step (0-based).
        total_steps: steps of the whole run.
        min_ratio: final multiplier (``min_lr / lr``).
        warmup_steps: steps of linear warm-up from ``1 / warmup_steps``.

    Returns:
        The multiplier.
    """
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps - 1)
    t = min(1.0, max(0.0, (step - warmup_steps) / span))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


class CanonModule(LightningModule):
    """Trains a correspondence network against the canonical mesh with per-sequence alignment.

    ``save_hyperparameters()`` stores the constructor arguments; under LightningCLI these are
    the parsed ``class_path``/``init_args`` of ``net`` and ``aligner``, so
    ``CanonModule.load_from_checkpoint(path)`` rebuilds the whole model without the config.

    Args:
        net: the correspondence network (e.g. :class:`~lightning_canon.models.CanonNet`):
            ``forward(images (N, 3, H, W) in [0, 1], vertices (M, 3))`` returning
            ``cos_logits`` (N, M, h, w) and ``mask_logits`` (N, h, w). Given as a builder
            (a config's ``class_path``/``init_args``, or any :class:`NetForMesh`), it is
            called with ``num_vertices=M`` of the mesh below; given as a module, its
            ``num_vertices`` must be M. A config or checkpoint written when configs stated
            ``num_vertices`` still loads when that value is M.
        aligner: the per-sequence alignment; ``None`` means ``SequenceAligner()`` (RANSAC).
        mesh: canonical mesh kind, ``"cube"``, ``"sphere"`` or ``"file"``.
        n_per_edge: cube subdivision (M = 6 n^2 - 12 n + 8; 14 gives the paper's 1016).
        num_vertices: sphere vertex count (default: the cube's M for ``n_per_edge``).
        mesh_path: mesh file for ``mesh="file"``.
        corr_weight: weight of the correspondence cross-entropy.
        mask_weight: lambda, weight of the mask loss.
        mask_band_width: half-width in feature pixels of the boundary band of the mask loss.
        mask_border: image-border feature pixels excluded from the band.
        mask_other_weight: mask-loss weight off the band.
        lr: peak learning rate of the non-backbone (and fully trained backbone) parameters.
        min_lr: final learning rate of the cosine schedule for those parameters; every group
            follows the same multiplier (LoRA ends at ``lora_lr * min_lr / lr``).
        lora_lr: peak learning rate of the LoRA parameters.
        weight_decay: AdamW weight decay (none on norms, biases and embeddings).
        betas: AdamW betas.
        fused_optimizer: PyTorch's fused AdamW (one kernel for all parameters: about a third of
            the plain AdamW's time in the CPU demo; on in configs/base.yaml). Gradient clipping
            works with it in float32 and bf16 (:meth:`configure_gradient_clipping`); under
            float16 mixed precision the gradients carry the loss scale, Lightning refuses to
            clip them in a fused optimiser, and a trainer with ``gradient_clip_val > 0`` gets
            the plain AdamW, with a warning.
        warmup_steps: linear warm-up steps.
        tau: softmax temperature until a ``TemperatureSchedule`` sets it (before every
            training step, from the schedule's first value on): what validating or predicting
            with an untrained module uses. The default is the default schedule's first value,
            so a config states the temperature once, in the schedule.
        readout: 3D point per pixel at inference: ``"argmax"`` vertex or ``"expected"`` point
            ``sum_m p_m V_m``.
        mask_threshold: inference foreground threshold on ``sigmoid(mask_logits)``.
        pnp_reproj_px: PnP RANSAC threshold, in feature-grid pixels.
        pnp_min_points: fewest foreground pixels for a pose ("no pose" below).
        compile_network: ``torch.compile`` the network's forward (``True``, or a dict of
            ``torch.compile`` arguments, e.g. ``{"mode": "max-autotune"}``); the alignment,
            renders, labels, losses and PnP stay eager. The network is compiled in place
            (``nn.Module.compile``): parameter names and checkpoints are unchanged.
    """

    def __init__(
        self,
        net: NetForMesh | nn.Module,
        aligner: SequenceAligner | None = None,
        mesh: str = "cube",
        n_per_edge: int = 14,
        num_vertices: int | None = None,
        mesh_path: str | None = None,
        corr_weight: float = 1.0,
        mask_weight: float = 1.0,
        mask_band_width: int = 2,
        mask_border: int = 2,
        mask_other_weight: float = 0.1,
        lr: float = 1e-4,
        min_lr: float = 1e-5,
        lora_lr: float = 1e-5,
        weight_decay: float = 0.05,
        betas: tuple[float, float] = (0.9, 0.999),
        fused_optimizer: bool = False,
        warmup_steps: int = 0,
        tau: float = temperature_at(0.0),
        readout: str = "argmax",
        mask_threshold: float = 0.5,
        pnp_reproj_px: float = 4.0,
        pnp_min_points: int = 10,
        compile_network: bool | dict[str, Any] = False,
    ) -> None:
        super().__init__()
        with warnings.catch_warnings():
            # Under LightningCLI the stored value of ``net`` is its class_path/init_args config;
            # built by hand, the module itself is stored so that the checkpoint still rebuilds.
            warnings.filterwarnings("ignore", message=".*is an instance of `nn.Module`.*")
            self.save_hyperparameters()
        if readout not in READOUTS:
            raise ValueError(f"readout must be one of {READOUTS}, got {readout!r}")
        canonical = build_canonical_mesh(mesh, n_per_edge, num_vertices, mesh_path)
        M = int(canonical.vertices.shape[0])
        mesh_desc = f"the {mesh} mesh (n_per_edge={n_per_edge}, num_vertices={num_vertices})"
        if not isinstance(net, nn.Module):
            stated = getattr(net, "keywords", {}).get("num_vertices")  # a config that states M
            if stated is not None and int(stated) != M:
                raise ValueError(
                    f"net num_vertices={stated} but {mesh_desc} has M={M} "
                    "vertices; drop num_vertices from the net's init_args: the module sizes the "
                    "network from its mesh"
                )
            net = net(num_vertices=M)
        net_vertices = getattr(net, "num_vertices", None)
        if net_vertices is not None and int(net_vertices) != M:
            raise ValueError(
                f"net.num_vertices={net_vertices} but {mesh_desc} has M={M} "
                "vertices; build the net with num_vertices=M, or pass its class and arguments "
                "and let the module size it"
            )
        self.net = net
        if compile_network:
            net.compile(**({} if compile_network is True else dict(compile_network)))
        self.aligner = aligner if aligner is not None else SequenceAligner()
        self.register_buffer("vertices", canonical.vertices.float())
        self.register_buffer("faces", canonical.faces.long())
        self._cube_half_extent = float(canonical.vertices.abs().max())
        self.register_buffer("tau", torch.tensor(float(tau)))
        self.readout = readout
        # Last step's targets for image logging (references only; no copies, no syncs).
        self.last_targets: dict[str, Tensor] = {}
        self._saved_step = 0

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Remember the step the weights were saved at (:attr:`alignment_step`)."""
        self._saved_step = int(checkpoint.get("global_step", 0))

    @property
    def alignment_step(self) -> int:
        """The step the aligner runs at: while fitting, the trainer's; otherwise the step of the
        loaded checkpoint (or the trainer's, when later), so that a sequence is aligned as
        validation at that step aligned it (the identity before the aligner's ``start_step``,
        and the same RANSAC draws). ``trainer.validate(ckpt_path=...)`` restores the weights
        but not the step, which then stays 0."""
        if self._trainer is None:
            return self._saved_step
        if self.trainer.state.fn == TrainerFn.FITTING:
            return self.global_step
        return max(self.global_step, self._saved_step)

    @property
    def num_vertices(self) -> int:
        """M, the canonical mesh's vertex count."""
        return int(self.vertices.shape[0])

    def set_tau(self, value: float) -> None:
        """Set the softmax temperature (called by ``TemperatureSchedule``)."""
        self.tau.fill_(float(value))

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        """Network outputs for (N, 3, H, W) images in [0, 1]; see ``CanonNet.forward``."""
        return self.net(images, self.vertices)

    # ------------------------------------------------------------------ training
    def _render(self, K_feat: Tensor, R: Tensor, t: Tensor, size: tuple[int, int]):
        """The canonical mesh's surface point and coverage per feature pixel.

        The cube's triangles tile the faces of a box, so it is rendered by one ray-box
        intersection per pixel (the same surface, a fraction of the cost); other meshes by
        the triangle rasterizer.
        """
        K_feat, R, t = K_feat.float(), R.float(), t.float()
        if self.hparams.mesh == "cube":
            return render_box(self._cube_half_extent, K_feat, R, t, size)
        return rasterize(self.vertices, self.faces, K_feat, R, t, size)

    @torch.no_grad()
    def _align_groups(
        self,
        batch: dict[str, Any],
        cos: Tensor,
        summary: SoftmaxSummary | None = None,
    ):
        """Per-sequence alignment of a batch of groups from the network's cosine logits.

        Args:
            batch: image (B, V, 3, H, W), valid (B, V, H, W) (optional), K, R_cam_seq,
                t_cam_seq.
            cos: (B*V, M, h, w) cosine logits of the flattened views.
            summary: their softmax summary with directions
                (:func:`~lightning_canon.losses.softmax_summary`) when already computed.

        Returns:
            ``(AlignmentResult, render under the SfM cameras, K_feat (B*V, 3, 3), valid on
            the grid (B*V, h, w))``.
        """
        images = batch[schema.BATCH_IMAGE]
        B, V, _, H, W = images.shape
        M, h, w = cos.shape[1:]
        with torch.autocast(device_type=self.device.type, enabled=False):
            K_feat = feature_grid_intrinsics(
                batch[schema.BATCH_K].flatten(0, 1).float(), (H, W), (h, w)
            )
            valid_img = batch.get(schema.BATCH_VALID)
            if valid_img is None:
                valid = torch.ones(B * V, h, w, dtype=torch.bool, device=self.device)
            else:
                valid = valid_on_grid(valid_img.flatten(0, 1), (h, w))  # (B*V, h, w)
            R_cam_seq = batch[schema.BATCH_R].float()
            t = batch[schema.BATCH_T].flatten(0, 1).float()
            seq = self._render(K_feat, R_cam_seq.flatten(0, 1), t, (h, w))
            align = self.aligner(
                cos.detach().view(B, V, M, h, w),
                self.tau,
                self.vertices,
                seq.points.view(B, V, h, w, 3),
                (seq.mask & valid).view(B, V, h, w),
                step=self.alignment_step,
                summary=summary,
            )
        return align, seq, K_feat, valid

    def compute_losses(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        """Forward, align, label and score one training batch.

        Args:
            batch: a training batch (``lightning_canon.data.schema`` keys): image
                (B, K, 3, H, W), valid (B, K, H, W), K (B, K, 3, 3), R_cam_seq (B, K, 3, 3),
                t_cam_seq (B, K, 3).

        Returns:
            dict of scalar terms: ``loss``, ``corr_ce``, ``mask_loss``, ``mask_bce``,
            ``mask_dice``, ``label_acc``, ``entropy``, ``inlier_ratio``, ``align_cos``,
            ``align_angle_deg``, ``visible_frac``.
        """
        images = batch[schema.BATCH_IMAGE]
        B, V, _, H, W = images.shape
        out = self(images.flatten(0, 1))  # (B*V, ...)
        cos = out["cos_logits"]  # (B*V, M, h, w)
        h, w = cos.shape[-2:]
        with torch.no_grad(), torch.autocast(device_type=self.device.type, enabled=False):
            # One summary of the softmax, shared by the alignment and the loss (whose gradient
            # is analytic: no graph through it).
            summary = softmax_summary(cos.detach(), self.tau, self.vertices, argmax=False)
            align, seq, K_feat, valid = self._align_groups(batch, cos, summary)
            R_cam_seq = batch[schema.BATCH_R].float()  # (B, V, 3, 3)
            t = batch[schema.BATCH_T].flatten(0, 1).float()  # (B*V, 3)
            if self.aligner.keeps_identity(self.global_step):
                cube = seq
            else:
                R_cam_cube = aligned_cameras(R_cam_seq, align.R_cube_seq)  # (B, V, 3, 3)
                cube = self._render(K_feat, R_cam_cube.flatten(0, 1), t, (h, w))
            labels = nearest_vertex(cube.points, self.vertices)  # (B*V, h, w)
            supervised = cube.mask & valid
            entropy, _ = masked_image_mean(align.entropy.flatten(0, 1), supervised)
        self.last_targets = {"labels": labels, "mask": supervised, "valid": valid}
        corr = correspondence_loss(cos, labels, supervised, self.tau, summary=summary)
        msk = mask_loss(
            out["mask_logits"],
            cube.mask,
            valid,
            band_width=self.hparams.mask_band_width,
            border=self.hparams.mask_border,
            other_weight=self.hparams.mask_other_weight,
        )
        loss = self.hparams.corr_weight * corr["corr_ce"] + self.hparams.mask_weight * msk["loss"]
        return {
            "loss": loss,
            "corr_ce": corr["corr_ce"],
            "mask_loss": msk["mask_loss"],
            "mask_bce": msk["mask_bce"],
            "mask_dice": msk["mask_dice"],
            "label_acc": corr["label_acc"],
            "entropy": entropy,
            "inlier_ratio": align.inlier_ratio.mean(),
            "align_cos": align.align_cos.mean(),
            "align_angle_deg": align.angle_deg.mean(),
            "visible_frac": supervised.float().mean(),
        }

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        """One optimisation step; logs every term as ``train/<term>``."""
        terms = self.compute_losses(batch)
        n = int(batch[schema.BATCH_IMAGE].shape[0] * batch[schema.BATCH_IMAGE].shape[1])
        logged = {f"train/{k}": v.detach() for k, v in terms.items() if k != "loss"}
        logged["train/tau"] = self.tau
        self.log_dict(logged, on_step=True, on_epoch=False, batch_size=n)
        self.log("train/loss", terms["loss"].detach(), prog_bar=True, batch_size=n)
        return terms["loss"]

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_pose(
        self,
        images: Tensor,
        K: Tensor,
        valid: Tensor | None = None,
        readout: str | None = None,
    ) -> dict[str, Tensor]:
        """Single-image pose in the canonical (cube) frame: ``x_cam = R @ x_cube + t``.

        Per feature pixel, the 3D point is the argmax vertex (or the expected point
        ``sum_m p_m V_m``); pixels with ``sigmoid(mask) > mask_threshold`` (and valid crop
        content) become 2D-3D pairs at the feature-pixel centres ``(j + 0.5, i + 0.5)`` with
        intrinsics scaled to the grid; PnP + RANSAC (``pnp_reproj_px`` at the grid). Fewer
        than ``pnp_min_points`` pairs, or a degenerate set, give ``ok = False`` ("no pose").
        Translation is in cube units (up to the object's unknown scale).

        Args:
            images: (N, 3, H, W) in [0, 1].
            K: (N, 3, 3) pixel intrinsics of the crops.
            valid: optional (N, H, W) bool valid crop content.
            readout: overrides ``self.readout``.

        Returns:
            dict: ``R`` (N, 3, 3), ``t`` (N, 3) float32 on the module's device, ``ok`` (N,)
            bool, ``num_points`` (N,), ``num_inliers`` (N,), ``inlier_ratio`` (N,),
            ``entropy`` (N,) mean normalised entropy over the used pixels, ``points3d``
            (N, h, w, 3) the per-pixel 3D readout, ``mask`` (N, h, w) the pixels used.
        """
        return self._pose_from_outputs(self(images), images.shape[-2:], K, valid, readout)

    @torch.no_grad()
    def _pose_from_outputs(
        self,
        out: dict[str, Tensor],
        image_size: tuple[int, int],
        K: Tensor,
        valid: Tensor | None = None,
        readout: str | None = None,
    ) -> dict[str, Tensor]:
        """:meth:`predict_pose` from the network outputs of (N, 3, H, W) images."""
        readout = readout or self.readout
        if readout not in READOUTS:
            raise ValueError(f"readout must be one of {READOUTS}, got {readout!r}")
        H, W = image_size
        cos = out["cos_logits"].float()
        N = cos.shape[0]
        h, w = cos.shape[-2:]
        with torch.autocast(device_type=self.device.type, enabled=False):
            fg = torch.sigmoid(out["mask_logits"].float()) > self.hparams.mask_threshold
            if valid is not None:
                fg = fg & valid_on_grid(valid, (h, w))
            summary = softmax_summary(cos, self.tau)
            if readout == "argmax":
                points3d = self.vertices[summary.argmax]  # (N, h, w, 3)
            else:
                p = torch.softmax(cos / self.tau, dim=1)  # (N, M, h, w)
                points3d = torch.einsum("nmhw,mc->nhwc", p, self.vertices)
            entropy_map = summary.entropy
            used = fg.float()
            entropy = (entropy_map * used).flatten(1).sum(1) / used.flatten(1).sum(1).clamp_min(1)
            K_feat = feature_grid_intrinsics(K.float(), (H, W), (h, w))
            centers = grid_pixel_centers(h, w, dtype=torch.float64, device="cpu")
            p2d = centers.reshape(1, h * w, 2).expand(N, -1, -1)
            p3d = points3d.reshape(N, h * w, 3).detach().to("cpu", torch.float64)
            use = fg.reshape(N, h * w).cpu()
            result = solve_pnp_batch(
                p2d,
                p3d,
                K_feat.detach().to("cpu", torch.float64),
                valid=use,
                reproj_px=self.hparams.pnp_reproj_px,
                min_points=self.hparams.pnp_min_points,
            )
        return {
            "R": result.R.float().to(self.device),
            "t": result.t.float().to(self.device),
            "ok": result.ok.to(self.device),
            "num_points": use.sum(dim=1).to(self.device),
            "num_inliers": result.num_inliers.to(self.device),
            "inlier_ratio": result.inlier_ratio.float().to(self.device),
            "entropy": entropy,
            "points3d": points3d,
            "mask": fg,
        }

    def _flatten_views(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor | None]:
        images = batch[schema.BATCH_IMAGE]
        K = batch[schema.BATCH_K]
        valid = batch.get(schema.BATCH_VALID)
        if images.ndim == 5:
            images, K = images.flatten(0, 1), K.flatten(0, 1)
            valid = valid.flatten(0, 1) if valid is not None else None
        return images, K, valid

    def validation_step(
        self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0
    ) -> dict[str, Any]:
        """Single-view poses of an evaluation batch, for ``PnPValidation`` to aggregate.

        Returns:
            dict (CPU tensors, one entry per view): ``R_pred`` (N, 3, 3), ``ok`` (N,),
            ``R_gt`` (N, 3, 3) when the batch has ground truth, ``symmetry`` (N,),
            ``category`` (list of N names), ``sequence_id`` (list of N), ``dataloader_idx``;
            for groups of several views with ground truth and SfM cameras, also ``frame``
            (G, 3, 3): each sequence aligned by the aligner from its views, as in training,
            and ``R_cube_obj`` between that aligned frame and the true object frame
            (``lightning_canon.eval.metrics.frame_agreement`` scores how well they agree).
        """
        images, K, valid = self._flatten_views(batch)
        net_out = self(images)
        pose = self._pose_from_outputs(net_out, images.shape[-2:], K, valid)
        views = batch[schema.BATCH_IMAGE].shape[1] if batch[schema.BATCH_IMAGE].ndim == 5 else 1
        out: dict[str, Any] = {
            "R_pred": pose["R"].detach().cpu(),
            "ok": pose["ok"].detach().cpu(),
            "num_inliers": pose["num_inliers"].detach().cpu(),
            "dataloader_idx": dataloader_idx,
        }
        if schema.BATCH_R_GT in batch:
            R_gt = batch[schema.BATCH_R_GT]
            out["R_gt"] = (R_gt.flatten(0, 1) if R_gt.ndim == 4 else R_gt).detach().float().cpu()
        if schema.BATCH_SYMMETRY in batch:
            sym = torch.as_tensor(batch[schema.BATCH_SYMMETRY]).reshape(-1).long().cpu()
            out["symmetry"] = sym.repeat_interleave(views)
        for key in (schema.BATCH_CATEGORY, schema.BATCH_SEQUENCE):
            if key in batch:
                out[key] = [str(c) for c in batch[key] for _ in range(views)]
        if views > 1 and schema.BATCH_R_GT in batch and schema.BATCH_R in batch:
            # The emergence measure: each sequence aligned from its views as in training, and
            # its aligned frame compared with the truth, R_cube_obj = R_cam_cube^T R_cam_obj.
            align = self._align_groups(batch, net_out["cos_logits"])[0]
            R_cam_cube = aligned_cameras(batch[schema.BATCH_R].float(), align.R_cube_seq)
            R_cube_obj = R_cam_cube.transpose(-1, -2) @ batch[schema.BATCH_R_GT].float()
            out["frame"] = project_to_so3(R_cube_obj.double().sum(dim=1)).float().cpu()
        return out

    def test_step(self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0):
        """As :meth:`validation_step`."""
        return self.validation_step(batch, batch_idx, dataloader_idx)

    def predict_step(self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0):
        """Poses for a batch of crops (``image`` (N, [V,] 3, H, W) and ``K``)."""
        images, K, valid = self._flatten_views(batch)
        pose = self.predict_pose(images, K, valid)
        return {k: v for k, v in pose.items() if k not in ("points3d",)}

    # ------------------------------------------------------------------ optimisation
    def _total_steps(self) -> int:
        trainer = self.trainer
        total = trainer.estimated_stepping_batches
        if total is None or not math.isfinite(total) or total <= 0:
            total = trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else 1
        return int(total)

    def _fused_refused(self) -> bool:
        """Whether the trainer would refuse a fused optimiser (a loss scale + clipping)."""
        trainer = self._trainer
        if trainer is None:
            return False
        return _loss_scaled(trainer.precision_plugin) and float(trainer.gradient_clip_val or 0) > 0

    def configure_gradient_clipping(
        self,
        optimizer: torch.optim.Optimizer,
        gradient_clip_val: float | None = None,
        gradient_clip_algorithm: str | None = None,
    ) -> None:
        """Lightning's clipping, for the fused AdamW under bf16 mixed precision too.

        Lightning's mixed-precision plugin refuses to clip for an optimiser that unscales its
        own gradients (the fused AdamW), since under float16 they still carry the loss scale.
        bf16 has no loss scale: the gradients are the true ones, and they are clipped as
        under full precision (``Precision.clip_gradients``: ``clip_grad_norm_`` or
        ``clip_grad_value_`` over the optimiser's parameters, before its step).
        """
        plugin = self.trainer.precision_plugin
        if isinstance(plugin, MixedPrecision) and not _loss_scaled(plugin):
            if gradient_clip_val:
                algorithm = GradClipAlgorithmType(gradient_clip_algorithm or "norm")
                Precision.clip_gradients(plugin, optimizer, float(gradient_clip_val), algorithm)
            return
        super().configure_gradient_clipping(optimizer, gradient_clip_val, gradient_clip_algorithm)

    def make_optimizer(self, fused: bool | None = None) -> torch.optim.AdamW:
        """AdamW on three groups: decay / no_decay (norms, biases, embeddings) / LoRA.

        Args:
            fused: PyTorch's fused kernel; ``None`` means ``fused_optimizer``.
        """
        groups = split_parameters(self.net)
        hp = self.hparams
        param_groups = []
        if groups["decay"]:
            param_groups.append(
                {"params": groups["decay"], "lr": hp.lr, "weight_decay": hp.weight_decay}
            )
        if groups["no_decay"]:
            param_groups.append({"params": groups["no_decay"], "lr": hp.lr, "weight_decay": 0.0})
        if groups["lora"]:
            param_groups.append(
                {"params": groups["lora"], "lr": hp.lora_lr, "weight_decay": hp.weight_decay}
            )
        fused = hp.fused_optimizer if fused is None else fused
        extra = {"fused": True} if fused else {}
        return torch.optim.AdamW(param_groups, lr=hp.lr, betas=tuple(hp.betas), **extra)

    def configure_optimizers(self) -> dict[str, Any]:
        """:meth:`make_optimizer` with a per-step cosine schedule (linear warm-up)."""
        hp = self.hparams
        fused = hp.fused_optimizer
        if fused and self._fused_refused():
            rank_zero_warn(
                "fused_optimizer is ignored: Lightning refuses gradient clipping with a fused "
                f"optimiser under a loss scale (precision={self.trainer.precision!r}); the plain "
                "AdamW is used"
            )
            fused = False
        optimizer = self.make_optimizer(fused)
        total = self._total_steps()
        min_ratio = hp.min_lr / hp.lr if hp.lr > 0 else 1.0
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: cosine_lr_factor(step, total, min_ratio, hp.warmup_steps)
        )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1},
        }
