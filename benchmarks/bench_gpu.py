"""GPU figures (run only where CUDA is present; untested on the CPU-only development machine).

- ``step``: one training step (``compute_losses`` + backward + AdamW) of the paper-size network
  under bf16 autocast, on a synthetic batch of B groups x K views of 256 px crops whose cameras
  look at the cube from distance 2 (no data loading);
- ``rasterize``: :func:`benchmarks.bench_rasterize.bench_rasterize` on the training workload
  (B*K views, 64x64, M = 1016);
- ``inference``: ``predict_pose`` images per second at M = 1016 on 256 px crops, bf16 autocast.

The backbone is a randomly initialised ViT of the requested size (``TinyViTBackbone``, same
FLOPs as DINOv3 of that size up to RoPE and registers); ``vit="l"`` is the paper's ViT-L/16.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import torch

from benchmarks.bench_inference import bench_inference, cube_vertex_count, vit_s_net_config
from benchmarks.bench_rasterize import bench_rasterize, cube_cameras
from benchmarks.bench_step import build_module, load_config

VIT_SIZES = {
    "s": {"embed_dim": 384, "depth": 12, "num_heads": 6, "layers": [3, 6, 9, 11]},
    "l": {"embed_dim": 1024, "depth": 24, "num_heads": 16, "layers": [6, 14, 18, 23]},
}


def _module(vit: str, n_per_edge: int, image_size: int):
    net = vit_s_net_config(cube_vertex_count(n_per_edge), image_size)
    net["init_args"]["backbone"]["init_args"].update(VIT_SIZES[vit])
    return build_module(load_config(), net=net, n_per_edge=n_per_edge)


def synthetic_batch(groups: int, views: int, size: int, device: str, seed: int = 0) -> dict:
    """A training batch of random crops whose cameras look at the cube from distance 2."""
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(groups, views, 3, size, size, generator=g)  # drawn before the cameras
    K, R, t = (
        x.reshape(groups, views, *x.shape[1:]) for x in cube_cameras(groups * views, size, g)
    )
    return {
        "image": image.to(device),
        "valid": torch.ones(groups, views, size, size, dtype=torch.bool, device=device),
        "K": K.contiguous().to(device),
        "R_cam_seq": R.to(device),
        "t_cam_seq": t.to(device),
    }


def bench_gpu(
    vit: str = "l",
    groups: int = 8,
    views: int = 4,
    image_size: int = 256,
    n_per_edge: int = 14,
    repeats: int = 10,
    inference_batch: int = 32,
) -> dict[str, Any]:
    """bf16 step time, rasteriser time and inference FPS on the current CUDA device.

    Args:
        vit: backbone size, ``"s"`` or ``"l"``.
        groups, views, image_size: the training batch (B, K, S).
        n_per_edge: cube subdivision (14: M = 1016).
        repeats: timed steps (median) after two warm-up steps.
        inference_batch: crops per ``predict_pose`` call.

    Returns:
        dict with ``device``, ``step_ms``, ``step_images_per_s``, ``peak_memory_gib``,
        ``rasterize`` (bench_rasterize's dict) and ``inference`` (bench_inference's dict).
    """
    if not torch.cuda.is_available():
        raise RuntimeError("bench_gpu needs CUDA")
    device = "cuda"
    torch.manual_seed(0)
    module = _module(vit, n_per_edge, image_size).to(device).train()
    optimizer = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-5)
    batch = synthetic_batch(groups, views, image_size, device)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            loss = module.compute_losses(batch)["loss"]
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 1.0)
        optimizer.step()

    torch.cuda.reset_peak_memory_stats()
    for _ in range(2):
        step()
    torch.cuda.synchronize()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    step_s = statistics.median(times)
    raster = bench_rasterize(batch=groups * views, size=image_size // 4, n_per_edge=n_per_edge,
                             device=device)  # fmt: skip
    with torch.autocast("cuda", dtype=torch.bfloat16):
        inference = bench_inference(module, image_size, inference_batch, repeats=5, device=device)
    return {
        "device": torch.cuda.get_device_name(),
        "vit": vit,
        "step_ms": 1e3 * step_s,
        "step_images_per_s": groups * views / step_s,
        "peak_memory_gib": torch.cuda.max_memory_allocated() / 2**30,
        "rasterize": raster,
        "inference": inference,
    }
