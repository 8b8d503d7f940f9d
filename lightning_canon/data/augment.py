"""Training augmentation: photometric (always) and geometric (from a global step on).

docs/design.md section 8. Photometric: ColorJitter(0.4, 0.4, 0.2, 0.1) p=0.8, grayscale p=0.2,
Gaussian blur p=0.4, drawn independently per view, run with kornia on a whole batch of views at once
(kornia's per-call overhead dominates on 64 px crops). Geometric, once the global step reaches
``start_step``: crop padding U(0.1, 0.25), re-crop p=0.7 to a sub-box of scale U(0.9, 1.0), in-plane
rotation U(-30, 30) deg p=0.3 (a camera roll: ``R := Rz @ R``, principal point rotated with the
image), 1-2 occlusion patches p=0.5 removed from ``valid``. Geometric choices are only *sampled*
here (:class:`~lightning_canon.data.crops.CropParams`);
:func:`~lightning_canon.data.crops.crop_group`
applies them with cameras updated through the same pixel affine as the image.

The global step reaches dataloader workers through :class:`SharedStep`, a ``multiprocessing``
shared integer created in the main process before the workers start and inherited by them.
All randomness goes through explicit generators passed in by the caller.
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lightning_canon.data.crops import CropParams, stratified_view_indices

__all__ = ["GeometricAugmentation", "PhotometricAugmentation", "SharedStep", "sample_crop_params"]


class SharedStep:
    """A global step shared with dataloader worker processes.

    Backed by a ``multiprocessing.Value`` in shared memory: the main process writes it
    (:meth:`set`), forked or spawned workers that received this object at start-up read the live
    value (:meth:`get`). Workers see the update with the delay of their prefetch queue.
    """

    def __init__(self, step: int = 0) -> None:
        self._value = mp.get_context().Value("q", int(step), lock=False)

    def set(self, step: int) -> None:
        self._value.value = int(step)

    def get(self) -> int:
        return int(self._value.value)


@dataclass
class GeometricAugmentation:
    """Geometric augmentation probabilities and ranges (docs/design.md section 8).

    Attributes:
        padding_range: crop padding fraction ~ U(lo, hi) per view.
        recrop_p: probability of re-cropping a view's padded box.
        recrop_scale: sub-box side as a fraction of the padded box side, ~ U(lo, hi).
        rotation_p: probability of an in-plane rotation.
        max_rotation_deg: rotation angle ~ U(-max, max) degrees.
        occlusion_p: probability of occluding a view.
        occlusion_count: number of patches, uniform integer in [lo, hi].
        occlusion_size: patch side as a fraction of the crop side, ~ U(lo, hi) per axis.
    """

    padding_range: tuple[float, float] = (0.1, 0.25)
    recrop_p: float = 0.7
    recrop_scale: tuple[float, float] = (0.9, 1.0)
    rotation_p: float = 0.3
    max_rotation_deg: float = 30.0
    occlusion_p: float = 0.5
    occlusion_count: tuple[int, int] = (1, 2)
    occlusion_size: tuple[float, float] = (0.15, 0.35)


def sample_crop_params(
    rng: np.random.Generator,
    frame_index: list[int],
    views_per_group: int,
    crop_size: int,
    *,
    padding: float = 0.1,
    geometric: GeometricAugmentation | None = None,
) -> CropParams:
    """Draw the crop choices of one training group.

    Views: one per temporal stratum, jittered
    (:func:`~lightning_canon.data.crops.stratified_view_indices`).
    Without ``geometric`` the crop is the mask box padded by ``padding``, no re-crop, rotation or
    occlusion; with it every view draws its own padding, re-crop, rotation and occluders.

    Args:
        rng: numpy generator (per worker, seeded from the run seed).
        frame_index: (V,) temporal index of the stored views.
        views_per_group: K.
        crop_size: S, for occluder boxes in crop pixels.
        padding: fixed padding fraction when geometric augmentation is off.
        geometric: the geometric augmentation to apply, or None.
    """
    views = stratified_view_indices(frame_index, views_per_group, rng)
    k = len(views)
    n_max = 0 if geometric is None else geometric.occlusion_count[1]
    params = CropParams(
        views=views,
        padding=np.full(k, float(padding)),
        recrop=np.tile([1.0, 0.5, 0.5], (k, 1)),
        angle=np.zeros(k),
        occluders=np.zeros((k, n_max, 4)),
        occluder_rgb=np.zeros((k, n_max, 3), np.uint8),
    )
    if geometric is None:
        return params
    g = geometric
    params.padding[:] = rng.uniform(*g.padding_range, size=k)
    do_recrop = rng.random(k) < g.recrop_p
    params.recrop[do_recrop, 0] = rng.uniform(*g.recrop_scale, size=int(do_recrop.sum()))
    params.recrop[do_recrop, 1:] = rng.random((int(do_recrop.sum()), 2))
    do_rotate = rng.random(k) < g.rotation_p
    params.angle[do_rotate] = np.deg2rad(
        rng.uniform(-g.max_rotation_deg, g.max_rotation_deg, size=int(do_rotate.sum()))
    )
    for i in np.flatnonzero(rng.random(k) < g.occlusion_p):
        for j in range(int(rng.integers(g.occlusion_count[0], g.occlusion_count[1] + 1))):
            w, h = rng.uniform(*g.occlusion_size, size=2) * crop_size
            x0, y0 = rng.uniform(0, crop_size - w), rng.uniform(0, crop_size - h)
            params.occluders[i, j] = (x0, y0, x0 + w, y0 + h)
            params.occluder_rgb[i, j] = rng.integers(0, 256, size=3)
    return params


class PhotometricAugmentation:
    """ColorJitter / grayscale / Gaussian blur, independently per view, on a batch of views.

    Args:
        brightness, contrast, saturation, hue: ColorJitter strengths (docs/design.md section 8:
            0.4, 0.4, 0.2, 0.1).
        jitter_p: ColorJitter probability (0.8).
        grayscale_p: RandomGrayscale probability (0.2).
        blur_p: RandomGaussianBlur probability (0.4).
        blur_kernel: odd blur kernel side in pixels.
        blur_sigma: blur sigma range in pixels.
    """

    def __init__(
        self,
        brightness: float = 0.4,
        contrast: float = 0.4,
        saturation: float = 0.2,
        hue: float = 0.1,
        jitter_p: float = 0.8,
        grayscale_p: float = 0.2,
        blur_p: float = 0.4,
        blur_kernel: int = 5,
        blur_sigma: tuple[float, float] = (0.1, 1.5),
    ) -> None:
        self.config: dict[str, Any] = dict(
            brightness=brightness,
            contrast=contrast,
            saturation=saturation,
            hue=hue,
            jitter_p=jitter_p,
            grayscale_p=grayscale_p,
            blur_p=blur_p,
            blur_kernel=blur_kernel,
            blur_sigma=blur_sigma,
        )
        # Built here (kornia imports in seconds): workers forked later inherit it ready to use.
        self._ops = self._build()

    def _build(self) -> torch.nn.Module:
        import kornia.augmentation as KA  # heavy import, only where augmentation runs

        c = self.config
        return torch.nn.Sequential(
            KA.ColorJitter(
                c["brightness"], c["contrast"], c["saturation"], c["hue"], p=c["jitter_p"]
            ),
            KA.RandomGrayscale(p=c["grayscale_p"]),
            KA.RandomGaussianBlur(
                (c["blur_kernel"], c["blur_kernel"]), c["blur_sigma"], p=c["blur_p"]
            ),
        )

    def __call__(self, images: Tensor, seed: int) -> Tensor:
        """Augment ``images`` (..., 3, H, W) in [0, 1]; every image draws its own parameters.

        kornia samples from torch's global generator; it is forked and seeded from ``seed`` so a
        call is reproducible and leaves the caller's generator untouched.
        """
        if images.ndim < 4 or images.shape[-3] != 3:
            raise ValueError(f"images must have shape (..., 3, H, W), got {tuple(images.shape)}")
        lead = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])  # (N, 3, H, W)
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            torch.manual_seed(seed)
            out = self._ops(flat).clamp_(0.0, 1.0)
        return out.reshape(*lead, *images.shape[-3:])
