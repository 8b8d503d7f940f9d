"""Training callbacks: temperature and augmentation schedules, PnP validation, image logging,
CPU threads."""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.accelerators import CPUAccelerator
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor

from lightning_canon.data import schema
from lightning_canon.viz import draw_axes

__all__ = [
    "AugmentationSchedule",
    "CorrespondenceImageLogger",
    "CpuThreads",
    "PnPValidation",
    "TemperatureSchedule",
    "cpu_has_bf16",
    "emulated_bf16_warning",
    "temperature_at",
]


def temperature_at(
    t: float,
    boundaries: Sequence[float] = (0.3, 0.8),
    values: Sequence[float] = (0.2, 0.17, 0.13, 0.1),
) -> float:
    """Piecewise-cosine temperature at training progress ``t`` in [0, 1].

    Stage i spans ``[b_{i-1}, b_i]`` (``b_{-1} = 0``, ``b_n = 1``) and goes from ``values[i]``
    to ``values[i + 1]`` along a half cosine:
    ``tau = v_end + (v_start - v_end) * (1 + cos(pi u)) / 2`` with ``u`` the progress inside
    the stage. The paper: 0.20 -> 0.17 up to 30 %, 0.17 -> 0.13 up to 80 %, 0.13 -> 0.10 after.

    Args:
        t: training progress, ``step / (total - 1)``; clamped to [0, 1].
        boundaries: increasing stage ends in (0, 1).
        values: ``len(boundaries) + 2`` temperatures at the stage ends.

    Returns:
        The temperature.
    """
    if len(values) != len(boundaries) + 2:
        raise ValueError(
            f"need len(values) == len(boundaries) + 2, got {len(values)} and {len(boundaries)}"
        )
    edges = [0.0, *[float(b) for b in boundaries], 1.0]
    if any(b <= a for a, b in zip(edges[:-1], edges[1:], strict=True)):
        raise ValueError(f"boundaries must increase strictly inside (0, 1), got {boundaries}")
    t = min(1.0, max(0.0, float(t)))
    for i in range(len(edges) - 1):
        lo, hi = edges[i], edges[i + 1]
        if t <= hi or i == len(edges) - 2:
            u = (t - lo) / (hi - lo)
            start, end = float(values[i]), float(values[i + 1])
            return end + (start - end) * 0.5 * (1.0 + math.cos(math.pi * u))
    return float(values[-1])  # unreachable


class TemperatureSchedule(Callback):
    """Sets ``pl_module.tau`` before every training step from the run's progress.

    ``t = global_step / (total - 1)`` with ``total = trainer.estimated_stepping_batches``;
    see :func:`temperature_at`. The value depends only on the step, so a resumed run continues
    the schedule exactly.

    Args:
        boundaries: stage ends as fractions of the run.
        values: temperatures at the stage ends.
    """

    def __init__(
        self,
        boundaries: Sequence[float] = (0.3, 0.8),
        values: Sequence[float] = (0.2, 0.17, 0.13, 0.1),
    ) -> None:
        temperature_at(0.0, boundaries, values)  # validate
        self.boundaries = tuple(float(b) for b in boundaries)
        self.values = tuple(float(v) for v in values)
        self._total: int | None = None

    def _total_steps(self, trainer: Trainer) -> int:
        if self._total is None:
            total = trainer.estimated_stepping_batches
            if total is None or not math.isfinite(total) or total <= 0:
                total = trainer.max_steps if trainer.max_steps > 0 else 1
            self._total = int(total)
        return self._total

    def tau_at(self, step: int, total: int) -> float:
        """Temperature at optimiser step ``step`` of ``total``."""
        return temperature_at(step / max(1, total - 1), self.boundaries, self.values)

    def on_train_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._total = None
        pl_module.set_tau(self.tau_at(trainer.global_step, self._total_steps(trainer)))

    def on_train_batch_start(
        self, trainer: Trainer, pl_module: LightningModule, batch: Any, batch_idx: int
    ) -> None:
        pl_module.set_tau(self.tau_at(trainer.global_step, self._total_steps(trainer)))


class CpuThreads(Callback):
    """Sets the intra-op threads of a CPU run so that its loader workers keep a core each.

    PyTorch starts one intra-op thread per physical core. In a CPU run the training loader's
    workers decode and crop on those same cores, and every parallel kernel then waits for the
    thread that a worker has pushed off its core. With ``threads="auto"`` the run keeps
    ``max(1, cores // processes - workers)`` threads (``cores``: those the process may run on;
    ``processes``: the trainer's processes on this machine; ``workers``: the datamodule's
    ``num_workers``), never more than PyTorch had. An ``OMP_NUM_THREADS`` in the environment
    is the user's choice and is left alone; so is every run that is not on the CPU. The
    previous count is restored when the run ends.

    The thread count changes how reductions are split, hence the float rounding and, over a
    long run, its numbers: a run is reproducible at the same count.

    Args:
        threads: ``"auto"`` (above) or a fixed count.
    """

    def __init__(self, threads: int | str = "auto") -> None:
        if threads != "auto" and not (isinstance(threads, int) and threads >= 1):
            raise ValueError(f"threads must be 'auto' or a positive integer, got {threads!r}")
        self.threads = threads
        self._before: int | None = None

    def count(self, trainer: Trainer) -> int | None:
        """The intra-op threads for ``trainer``'s run; None to leave PyTorch's count."""
        if not isinstance(trainer.accelerator, CPUAccelerator):
            return None
        if self.threads != "auto":
            return int(self.threads)
        if os.environ.get("OMP_NUM_THREADS"):
            return None
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        processes = max(1, trainer.world_size // max(1, trainer.num_nodes))
        workers = int(getattr(trainer.datamodule, "num_workers", 0) or 0)
        return max(1, min(torch.get_num_threads(), (cores or 1) // processes - workers))

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        threads = self.count(trainer)
        if threads is None or threads == torch.get_num_threads():
            return
        self._before = torch.get_num_threads()
        torch.set_num_threads(threads)

    def teardown(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        if self._before is not None:
            torch.set_num_threads(self._before)
            self._before = None


def cpu_has_bf16() -> bool | None:
    """Whether this x86 CPU has bf16 instructions (AVX512-BF16 or AMX); None elsewhere."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    found = [getattr(torch.cpu, name, None) for name in checks]
    if not any(found):
        return None
    return any(bool(check()) for check in found if check is not None)


def emulated_bf16_warning(trainer: Trainer) -> str | None:
    """Why a CPU run at ``bf16-mixed`` will be slow: an x86 CPU without bf16 instructions,
    where bf16 convolutions and matmuls are emulated (slower than float32).
    None when the run is not such a run."""
    if not isinstance(trainer.accelerator, CPUAccelerator) or trainer.precision != "bf16-mixed":
        return None
    if cpu_has_bf16() is not False:
        return None
    return (
        "precision bf16-mixed on a CPU without bf16 instructions (AVX512-BF16 or AMX): its "
        "convolutions and matmuls are emulated and slower than float32; pass "
        "--trainer.precision 32-true"
    )


class AugmentationSchedule(Callback):
    """Tells the datamodule the current step so its workers can stage the augmentation.

    Calls ``datamodule.set_global_step(trainer.global_step)`` at the start of training (also
    after a resume, when ``global_step`` is restored) and before every step. Geometric
    augmentation starts at the datamodule's ``geometric_aug_start_step`` unless
    ``geometric_start_step`` overrides it here.

    Args:
        geometric_start_step: optional override of the datamodule's start step.
    """

    def __init__(self, geometric_start_step: int | None = None) -> None:
        self.geometric_start_step = geometric_start_step

    @staticmethod
    def _datamodule(trainer: Trainer) -> Any:
        return getattr(trainer, "datamodule", None)

    def _push(self, trainer: Trainer) -> None:
        dm = self._datamodule(trainer)
        if dm is not None and hasattr(dm, "set_global_step"):
            dm.set_global_step(int(trainer.global_step))

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        dm = self._datamodule(trainer)
        if self.geometric_start_step is not None and dm is not None:
            if hasattr(dm, "geometric_aug_start_step"):
                dm.geometric_aug_start_step = int(self.geometric_start_step)
            else:
                rank_zero_warn("datamodule has no geometric_aug_start_step; override ignored")

    def on_train_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._push(trainer)

    def on_train_batch_start(
        self, trainer: Trainer, pl_module: LightningModule, batch: Any, batch_idx: int
    ) -> None:
        self._push(trainer)


_POSE_FIELDS = {"R_pred": (3, 3), "R_gt": (3, 3), "ok": (), "symmetry": ()}


class PnPValidation(Callback):
    """Single-view pose accuracy on held-out instances, through a per-category convention mapping.

    Collects the per-view outputs of ``CanonModule.validation_step`` on up to three loaders and
    scores them with :mod:`lightning_canon.eval.protocol`, the protocol of
    ``python -m lightning_canon.evaluate``: the *mapping* loader (training sequences, or a
    benchmark's training split, with their ground truth) fits the mappings ``B_c`` with
    ``R_gt ~ R_pred @ B_c`` (:func:`~lightning_canon.eval.protocol.fit_mappings`; a category
    it lacks gets the global mapping); the *evaluation* loader (held-out instances) is scored
    after mapping with the symmetry-aware geodesic error, failures counting as 180 deg; the
    optional *frames* loader (multi-view sequences without ground truth, such as uCO3D) gives
    the label-free view agreement. Every rank's views are gathered before scoring
    (:class:`~lightning_canon.eval.protocol.GatheredRows`). Logged (identical on every rank):

    - ``val/acc30``, ``val/acc15``, ``val/median_deg`` (all views pooled),
      ``val/category_acc30`` (mean over categories), ``val/acc30/<cat>``, ``val/median_deg/<cat>``;
    - ``val/pnp_ok``: fraction of evaluation views with a pose;
    - ``val/mapping_acc30``: the mapping set scored with its own mapping (single views);
    - ``val/frame_agree30``, ``val/frame_agree30/<cat>``: the emergence measure, mapping-free:
      each training sequence of the mapping loader aligned from its views as in training, and
      the fraction of a category's sequences whose aligned frame is within 30 deg of the
      category's medoid frame (``lightning_canon.eval.metrics.frame_agreement``), averaged
      over categories;
    - ``val/oracle_acc30``: ORACLE, per category the best of the 24 cube rotations by Acc@30
      chosen ON the evaluation set (:func:`~lightning_canon.eval.protocol.oracle_mappings`; an
      upper bound, not a transfer number);
    - ``val/view_agree30``, ``val/view_agree30/<cat>`` (frames loader only): per sequence, the
      fraction of its views whose single-view pose, moved into the sequence frame by the view's
      SfM camera, lies within 30 deg of the sequence's medoid view
      (``lightning_canon.eval.metrics.view_agreement``), averaged per category, then over
      categories. It needs no label, but it sees one sequence at a time: whether the sequences
      of a category share one frame (``val/frame_agree30``) can only be told from their true
      object frames.

    The pose metrics need an evaluation loader, ``val/frame_agree30`` an evaluation or mapping
    loader of labelled multi-view groups; each set is optional. ``last_mappings`` keeps the
    latest fitted ``B_c`` (category name -> (3, 3)).

    Args:
        mapping_dataloader_idx: index of the mapping loader among the validation loaders.
        eval_dataloader_idx: index of the evaluation loader.
        frames_dataloader_idx: index of the frames loader, or None (no frames loader).
        per_category: also log per-category numbers.
        oracle: also log the oracle number.
        inlier_deg: inlier threshold of the robust mapping fit.
        prefix: metric prefix.
    """

    def __init__(
        self,
        mapping_dataloader_idx: int = 0,
        eval_dataloader_idx: int = 1,
        frames_dataloader_idx: int | None = None,
        per_category: bool = True,
        oracle: bool = True,
        inlier_deg: float = 30.0,
        prefix: str = "val",
    ) -> None:
        self.mapping_dataloader_idx = mapping_dataloader_idx
        self.eval_dataloader_idx = eval_dataloader_idx
        self.frames_dataloader_idx = frames_dataloader_idx
        self.per_category = per_category
        self.oracle = oracle
        self.inlier_deg = inlier_deg
        self.prefix = prefix
        self._resolve_indices(None)
        self._device = torch.device("cpu")
        self._reset()
        self.last_metrics: dict[str, float] = {}
        self.last_mappings: dict[str, Tensor] = {}

    def _reset(self) -> None:
        from lightning_canon.eval.protocol import GatheredRows

        self._eval = GatheredRows(_POSE_FIELDS).to(self._device)
        self._mapping = GatheredRows(_POSE_FIELDS).to(self._device)
        self._frames = GatheredRows({"frame": (3, 3), "symmetry": ()}).to(self._device)
        self._views = GatheredRows({"agreement": ()}).to(self._device)

    def _start(self, pl_module: LightningModule | None) -> None:
        # The states live on the module's device: NCCL gathers CUDA tensors only.
        self._device = getattr(pl_module, "device", None) or torch.device("cpu")
        self._reset()

    def _resolve_indices(self, trainer: Trainer | None) -> None:
        """Use the datamodule's loader names (``val_loader_names``) when it declares them."""
        names = getattr(getattr(trainer, "datamodule", None), "val_loader_names", None)
        if names is None:
            self._mapping_idx, self._eval_idx = (
                self.mapping_dataloader_idx,
                self.eval_dataloader_idx,
            )
            fixed = self.frames_dataloader_idx
            self._views_idx = -1 if fixed is None else fixed
            return
        names = list(names)
        self._eval_idx = names.index("val") if "val" in names else self.eval_dataloader_idx
        self._mapping_idx = names.index("mapping") if "mapping" in names else -1
        self._views_idx = names.index("frames") if "frames" in names else -1

    def on_validation_epoch_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._resolve_indices(trainer)
        self._start(pl_module)

    def on_test_epoch_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        # The test loader holds held-out sequences; their own predictions fit the mapping
        # (reported under the test prefix; an optimistic number, like the oracle).
        self._mapping_idx, self._eval_idx, self._views_idx = 0, 0, -1
        self._start(pl_module)

    def _collect_views(self, outputs: Any, batch: Any) -> None:
        """View agreement of each group of a frames batch (single-view poses, SfM cameras)."""
        from lightning_canon.eval.metrics import view_agreement

        if not isinstance(outputs, dict) or "R_pred" not in outputs or not isinstance(batch, dict):
            return
        R_cam_seq = batch.get(schema.BATCH_R)
        if R_cam_seq is None or R_cam_seq.ndim != 4 or R_cam_seq.shape[1] < 2:
            return
        G, V = R_cam_seq.shape[:2]
        categories = outputs.get(schema.BATCH_CATEGORY, ["all"] * (G * V))
        agreement = view_agreement(
            outputs["R_pred"].double().reshape(G, V, 3, 3),
            R_cam_seq.detach().double().cpu(),
            outputs["ok"].bool().reshape(G, V),
        )
        self._views.update(list(categories[::V]), agreement=agreement)

    def _collect(self, outputs: Any, dataloader_idx: int, batch: Any = None) -> None:
        if dataloader_idx == self._views_idx:
            self._collect_views(outputs, batch)
            return
        if not isinstance(outputs, dict) or "R_pred" not in outputs or "R_gt" not in outputs:
            return
        n = outputs["R_pred"].shape[0]
        sym = torch.as_tensor(outputs.get("symmetry", torch.ones(n))).reshape(-1)
        categories = list(outputs.get(schema.BATCH_CATEGORY, ["all"] * n))
        row = {"R_pred": outputs["R_pred"], "R_gt": outputs["R_gt"], "ok": outputs["ok"]}
        for rows, idx in ((self._eval, self._eval_idx), (self._mapping, self._mapping_idx)):
            if dataloader_idx == idx:
                rows.update(categories, symmetry=sym, **row)
        frame = outputs.get("frame")
        if dataloader_idx == self._mapping_idx and frame is not None and 0 < frame.shape[0]:
            if n % frame.shape[0] == 0:
                views = n // frame.shape[0]
                self._frames.update(categories[::views], frame=frame, symmetry=sym[::views])

    def on_validation_batch_end(
        self,
        trainer: Trainer,
        pl_module: LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        self._collect(outputs, dataloader_idx, batch)

    def on_test_batch_end(
        self,
        trainer: Trainer,
        pl_module: LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        self._collect(outputs, dataloader_idx)

    def compute(self, prefix: str | None = None) -> dict[str, float]:
        """Metrics from everything collected so far (gathered over ranks).

        Args:
            prefix: metric prefix; ``self.prefix`` when None.
        """
        from lightning_canon.eval.metrics import frame_agreement
        from lightning_canon.eval.protocol import (
            ConventionMappings,
            PosePredictions,
            fit_mappings,
            score,
        )

        p = prefix or self.prefix
        metrics: dict[str, float] = {}
        views = self._views.gather()
        if views is not None:
            by_category: dict[str, list[float]] = {}
            for cat, value in zip(views["category"], views["agreement"].tolist(), strict=True):
                by_category.setdefault(cat, []).append(value)
            means = {c: sum(v) / len(v) for c, v in sorted(by_category.items())}
            self._add_agreement(metrics, f"{p}/view_agree30", means)
        ev, mp, frames = (r.gather() for r in (self._eval, self._mapping, self._frames))
        if ev is None:
            return metrics
        mappings = ConventionMappings({}, None)
        if mp is not None and bool(mp["ok"].bool().any()):
            mp = PosePredictions.of(mp)
            mappings = fit_mappings(mp, self.inlier_deg)
            own = score(mp, mappings, oracle=False).results["mapped"]["symmetric"]
            metrics[f"{p}/mapping_acc30"] = own["overall"]["acc30"]
        else:
            rank_zero_warn("PnPValidation: no mapping poses; the identity mapping is used")
        self.last_mappings = mappings.per_category

        if frames is not None:
            agreement = frame_agreement(frames["frame"], frames["category"], frames["symmetry"])
            self._add_agreement(metrics, f"{p}/frame_agree30", agreement)

        ev = PosePredictions.of(ev)
        scores = score(ev, mappings, oracle=self.oracle).results
        mapped = scores["mapped"]["symmetric"]
        metrics[f"{p}/acc30"] = mapped["overall"]["acc30"]
        metrics[f"{p}/acc15"] = mapped["overall"]["acc15"]
        metrics[f"{p}/median_deg"] = mapped["overall"]["median_deg"]
        metrics[f"{p}/category_acc30"] = mapped["category_mean"]["acc30"]
        metrics[f"{p}/pnp_ok"] = float(ev.ok.double().mean())
        if self.per_category:
            for cat, stats in mapped["per_category"].items():
                metrics[f"{p}/acc30/{cat}"] = stats["acc30"]
                metrics[f"{p}/median_deg/{cat}"] = stats["median_deg"]
        if self.oracle:
            metrics[f"{p}/oracle_acc30"] = scores["oracle"]["symmetric"]["overall"]["acc30"]
        return metrics

    def _add_agreement(self, metrics: dict[str, float], key: str, agreement: dict) -> None:
        """``key``: the mean of the per-category ``agreement`` (and each, with per_category)."""
        if not agreement:
            return
        metrics[key] = sum(agreement.values()) / len(agreement)
        if self.per_category:
            metrics.update({f"{key}/{cat}": value for cat, value in agreement.items()})

    def _finish(self, pl_module: LightningModule, prefix: str | None = None) -> None:
        metrics = self.compute(prefix)
        self.last_metrics = metrics
        for name, value in metrics.items():
            pl_module.log(name, float(value) if math.isfinite(value) else 0.0, sync_dist=False)
        self._reset()

    def on_validation_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.sanity_checking:
            self._reset()
            return
        self._finish(pl_module)

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._finish(pl_module, prefix="test")


def _vertex_colors(points: Tensor, scale: float) -> Tensor:
    """(..., 3) mesh-frame points -> (..., 3) RGB in [0, 1] (x -> R, y -> G, z -> B)."""
    return (points / (2.0 * scale) + 0.5).clamp(0.0, 1.0)


def _upsample(img: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((size, size), Image.NEAREST))


class CorrespondenceImageLogger(Callback):
    """Every ``every_n_steps`` steps, log correspondence maps and predicted axes of a few crops.

    One row per crop: the crop, the predicted correspondence colours (vertex xyz -> RGB) inside
    the predicted mask, the target colours of that step (rendered under the aligned camera),
    and the crop with the predicted cube axes. Sent to every configured logger: TensorBoard
    (``add_image``), W&B (``log_image``), otherwise PNG files under
    ``<log_dir>/images/`` (CSV logger).

    Args:
        every_n_steps: logging period in optimiser steps.
        num_images: crops shown.
        size: side length of each panel in pixels.
    """

    def __init__(self, every_n_steps: int = 200, num_images: int = 4, size: int = 128) -> None:
        self.every_n_steps = every_n_steps
        self.num_images = num_images
        self.size = size

    def render(self, pl_module: LightningModule, batch: dict[str, Any]) -> np.ndarray:
        """The (rows * size, 4 * size, 3) uint8 panel for the first crops of ``batch``."""
        images = batch[schema.BATCH_IMAGE].flatten(0, 1)[: self.num_images]
        K = batch[schema.BATCH_K].flatten(0, 1)[: self.num_images]
        was_training = pl_module.training
        pl_module.eval()
        try:
            pose = pl_module.predict_pose(images, K)
        finally:
            pl_module.train(was_training)
        n, _, H, W = images.shape
        scale = float(pl_module.vertices.abs().max())
        pred = _vertex_colors(pose["points3d"], scale) * pose["mask"][..., None]
        targets = pl_module.last_targets
        rows = []
        s = self.size
        for i in range(n):
            crop = (images[i].permute(1, 2, 0).clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
            crop_big = _upsample(crop, s)
            pred_img = _upsample((pred[i].cpu().numpy() * 255).astype(np.uint8), s)
            if "labels" in targets and i < targets["labels"].shape[0]:
                lab = pl_module.vertices[targets["labels"][i]]
                tgt = _vertex_colors(lab, scale) * targets["mask"][i][..., None]
                tgt_img = _upsample((tgt.cpu().numpy() * 255).astype(np.uint8), s)
            else:
                tgt_img = np.zeros_like(pred_img)
            K_big = K[i].double().cpu().numpy().copy()
            K_big[:2] *= np.array([[s / W], [s / H]])
            axes = crop_big.copy()
            if pose["ok"][i]:
                draw_axes(
                    axes,
                    K_big,
                    pose["R"][i].double().cpu().numpy(),
                    pose["t"][i].double().cpu().numpy(),
                    length=scale * 1.5,
                    width=2,
                )
            rows.append(np.concatenate([crop_big, pred_img, tgt_img, axes], axis=1))
        return np.concatenate(rows, axis=0)

    def on_train_batch_end(
        self,
        trainer: Trainer,
        pl_module: LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
    ) -> None:
        step = trainer.global_step
        if self.every_n_steps <= 0 or step % self.every_n_steps != 0 or not trainer.is_global_zero:
            return
        panel = self.render(pl_module, batch)
        self.log_panel(trainer, panel, step)

    @staticmethod
    def log_panel(trainer: Trainer, panel: np.ndarray, step: int) -> None:
        """Send a (H, W, 3) uint8 panel to every logger of ``trainer``."""
        from lightning.pytorch.loggers import TensorBoardLogger, WandbLogger

        saved = False
        for logger in trainer.loggers:
            if isinstance(logger, TensorBoardLogger):
                logger.experiment.add_image(
                    "train/correspondences", panel, global_step=step, dataformats="HWC"
                )
            elif isinstance(logger, WandbLogger):
                logger.log_image(key="train/correspondences", images=[panel], step=step)
            elif not saved and getattr(logger, "log_dir", None):
                from PIL import Image

                folder = os.path.join(logger.log_dir, "images")
                os.makedirs(folder, exist_ok=True)
                Image.fromarray(panel).save(os.path.join(folder, f"correspondences_{step:07d}.png"))
                saved = True
