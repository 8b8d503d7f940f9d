"""Training augmentation: photometric (always) and geometric (from a global step on).

docs/design.md section 8. Photometric: ColorJitter(0.4, 0.4, 0.2, 0.1) p=0.8, grayscale p=0.2,
Gaussian blur p=0.4, drawn independently per view, on a whole batch of views at once with
torchvision's formulas (the hue shift through HSV; luma weights 0.299, 0.587, 0.114; a separable
5-tap blur, reflected at the border). Geometric, once the global step reaches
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

__all__ = [
    "GeometricAugmentation",
    "PhotometricAugmentation",
    "SharedStep",
    "adjust_brightness",
    "adjust_contrast",
    "adjust_hue",
    "adjust_saturation",
    "gaussian_blur",
    "sample_crop_params",
]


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


_LUMA = (0.299, 0.587, 0.114)  # ITU-R BT.601, as torchvision's and kornia's grayscale
# hsv -> rgb per channel: c = V - V S clamp(min(k, 4 - k), 0, 1), k = (n + 6 H) mod 6 with
# n = 5, 3, 1 for red, green, blue (H in turns).
_HSV_OFFSETS = (5.0, 3.0, 1.0)


def _gray(x: Tensor) -> Tensor:
    """(n, 3, H, W) -> (n, 1, H, W) luma."""
    r, g, b = x.unbind(1)
    return (_LUMA[0] * r + _LUMA[1] * g + _LUMA[2] * b)[:, None]


def _per_image(factor: Tensor) -> Tensor:
    return factor[:, None, None, None]


def adjust_brightness(x: Tensor, factor: Tensor) -> Tensor:
    """``clamp(f x, 0, 1)`` per image (torchvision's ``adjust_brightness``); ``factor`` (n,)."""
    return (x * _per_image(factor)).clamp_(0.0, 1.0)


def adjust_contrast(x: Tensor, factor: Tensor) -> Tensor:
    """Blend with the image's mean luma: ``clamp(f x + (1 - f) mean, 0, 1)`` per image."""
    f = _per_image(factor)
    mean = _gray(x).mean(dim=(-2, -1), keepdim=True)
    return (x * f + mean * (1.0 - f)).clamp_(0.0, 1.0)


def adjust_saturation(x: Tensor, factor: Tensor) -> Tensor:
    """Blend with the pixel's luma: ``clamp(f x + (1 - f) gray, 0, 1)`` per image."""
    f = _per_image(factor)
    return (x * f + _gray(x) * (1.0 - f)).clamp_(0.0, 1.0)


def adjust_hue(x: Tensor, shift: Tensor) -> Tensor:
    """Rotate each image's hue by ``shift`` turns (n,) in HSV, keeping saturation and value.

    ``x`` in [0, 1]. The hue is read from the largest channel (red, then green, then blue on a
    tie) in sextants; grey pixels (max = min) keep their colour.
    """
    r, g, b = x.unbind(1)
    # Elementwise over the three planes: much faster on the CPU than reducing over dim 1.
    top = torch.maximum(torch.maximum(r, g), b)  # (n, H, W)
    delta = top - torch.minimum(torch.minimum(r, g), b)
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    sextant = torch.where(
        r == top,
        (g - b) / safe,
        torch.where(g == top, (b - r) / safe + 2.0, (r - g) / safe + 4.0),
    )
    sextant = sextant + 6.0 * shift[:, None, None]
    offsets = torch.tensor(_HSV_OFFSETS, dtype=x.dtype, device=x.device)[None, :, None, None]
    k = torch.remainder(sextant[:, None] + offsets, 6.0)  # (n, 3, H, W)
    return top[:, None] - delta[:, None] * torch.minimum(k, 4.0 - k).clamp_(0.0, 1.0)


def gaussian_blur(x: Tensor, sigma: Tensor, kernel: int) -> Tensor:
    """Separable Gaussian blur of each image with its own ``sigma`` (n,), in pixels.

    ``kernel`` odd taps per axis, weights ``exp(-d^2 / 2 sigma^2)`` normalised to sum 1; the
    image is reflected at its border (kornia's and torchvision's default).
    """
    n, c, H, W = x.shape
    d = torch.arange(kernel, dtype=x.dtype, device=x.device) - kernel // 2
    w = torch.exp(-(d**2) / (2.0 * sigma.to(x.dtype)[:, None] ** 2))  # (n, kernel)
    w = (w / w.sum(dim=1, keepdim=True)).repeat_interleave(c, dim=0)  # (n c, kernel)
    pad = kernel // 2
    y = torch.nn.functional.pad(x.reshape(1, n * c, H, W), (pad, pad, pad, pad), mode="reflect")
    y = torch.nn.functional.conv2d(y, w[:, None, None, :], groups=n * c)  # along x
    y = torch.nn.functional.conv2d(y, w[:, None, :, None], groups=n * c)  # along y
    return y.reshape(n, c, H, W)


class PhotometricAugmentation:
    """ColorJitter / grayscale / Gaussian blur, independently per view, on a batch of views.

    The jitter applies brightness, contrast, saturation and hue in one random order per call
    (as kornia's ``ColorJitter``), each view with its own factors: brightness and contrast in
    ``[1 - b, 1 + b]``, saturation in ``[1 - s, 1 + s]``, hue in ``[-h, h]`` turns.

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
        if blur_kernel < 1 or blur_kernel % 2 == 0:
            raise ValueError(f"blur_kernel must be a positive odd integer, got {blur_kernel}")
        if not 0.0 < blur_sigma[0] <= blur_sigma[1]:
            raise ValueError(f"blur_sigma must be a range 0 < lo <= hi, got {blur_sigma}")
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

    def __call__(self, images: Tensor, seed: int) -> Tensor:
        """Augment ``images`` (..., 3, H, W) in [0, 1]; every image draws its own parameters.

        Every draw comes from a generator seeded with ``seed``, in a fixed sequence, so a call
        is reproducible and leaves torch's global generator untouched.
        """
        if images.ndim < 4 or images.shape[-3] != 3:
            raise ValueError(f"images must have shape (..., 3, H, W), got {tuple(images.shape)}")
        c = self.config
        lead = images.shape[:-3]
        out = images.reshape(-1, *images.shape[-3:]).to(torch.float32, copy=True)  # (N, 3, H, W)
        n = out.shape[0]
        gen = torch.Generator().manual_seed(seed)

        def uniform(lo: float, hi: float) -> Tensor:
            return lo + (hi - lo) * torch.rand(n, generator=gen)

        jitter = torch.rand(n, generator=gen) < c["jitter_p"]
        order = torch.randperm(4, generator=gen).tolist()
        factors = (
            uniform(max(0.0, 1.0 - c["brightness"]), 1.0 + c["brightness"]),
            uniform(max(0.0, 1.0 - c["contrast"]), 1.0 + c["contrast"]),
            uniform(max(0.0, 1.0 - c["saturation"]), 1.0 + c["saturation"]),
            uniform(-c["hue"], c["hue"]),
        )
        gray = torch.rand(n, generator=gen) < c["grayscale_p"]
        blur = torch.rand(n, generator=gen) < c["blur_p"]
        sigma = uniform(*c["blur_sigma"])
        steps = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)
        with torch.no_grad():
            if jitter.any():
                x = out[jitter].clamp_(0.0, 1.0)
                for i in order:
                    x = steps[i](x, factors[i][jitter])
                out[jitter] = x
            if gray.any():
                out[gray] = _gray(out[gray]).expand(-1, 3, -1, -1)
            if blur.any():
                out[blur] = gaussian_blur(out[blur], sigma[blur], c["blur_kernel"])
            out.clamp_(0.0, 1.0)
        return out.to(images.dtype).reshape(*lead, *images.shape[-3:])
