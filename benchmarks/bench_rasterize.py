"""Time the rasterizer on the training workload: B views of the canonical cube at feature size.

Run ``python benchmarks/bench_rasterize.py [--batch 32 --size 64 --n-per-edge 14]``; prints the
median wall time of :func:`lightning_canon.geometry.rasterize.rasterize` over repeated calls.
"""

from __future__ import annotations

import statistics
import time

import torch

from lightning_canon.command_line import OneLineArgumentParser
from lightning_canon.geometry.mesh import cube_mesh
from lightning_canon.geometry.rasterize import rasterize
from lightning_canon.geometry.rotations import random_rotation


def cube_cameras(
    n: int, size: int, generator: torch.Generator, dtype: torch.dtype = torch.float32, device="cpu"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``n`` cameras looking at the cube's centre from distance 2, ``x_cam = R x + (0, 0, 2)``
    with random rotations R, focal length ``1.6 size`` (the cube fills most of a ``size`` crop).

    Returns:
        ``(K (n, 3, 3) expanded, R (n, 3, 3), t (n, 3))``.
    """
    R = random_rotation(n, generator=generator, dtype=dtype).to(device)
    t = torch.tensor([0.0, 0.0, 2.0], dtype=dtype, device=device).expand(n, 3).contiguous()
    f = 1.6 * size
    K = torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.to(device).expand(n, 3, 3), R, t


def bench_rasterize(
    batch: int = 32,
    size: int = 64,
    n_per_edge: int = 14,
    repeats: int = 20,
    warmup: int = 3,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    seed: int = 0,
    threads: int | None = None,
) -> dict:
    """Median time of one ``rasterize`` call for ``batch`` random views of the cube.

    The cameras are :func:`cube_cameras`: the cube fills most of the image, as in a crop
    around the object.

    Args:
        batch: number of views B.
        size: image height and width.
        n_per_edge: cube subdivision (14: 1016 vertices, 2028 triangles).
        repeats: timed calls after the warm-up.
        warmup: untimed calls first.
        device: torch device.
        dtype: float32 or float64.
        seed: camera randomness.
        threads: torch intra-op threads for the run (restored after); None keeps the current.

    Returns:
        dict with the wall-clock ``median_ms``, ``min_ms``, ``max_ms``, the process CPU time
        per call ``median_cpu_ms`` (summed over threads; less sensitive to other processes on
        a shared machine), the workload parameters and ``covered_fraction`` (mean coverage).
    """
    previous_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        mesh = cube_mesh(n_per_edge, dtype=dtype, device=device)
        K, R, t = cube_cameras(batch, size, torch.Generator().manual_seed(seed), dtype, device)

        def once() -> torch.Tensor:
            raster = rasterize(mesh.vertices, mesh.faces, K, R, t, size)
            if raster.mask.is_cuda:
                torch.cuda.synchronize()
            return raster.mask

        for _ in range(warmup):
            mask = once()
        times, cpu_times = [], []
        for _ in range(repeats):
            start, cpu_start = time.perf_counter(), time.process_time()
            mask = once()
            times.append(1e3 * (time.perf_counter() - start))
            cpu_times.append(1e3 * (time.process_time() - cpu_start))
        return {
            "name": "rasterize",
            "batch": batch,
            "size": size,
            "n_per_edge": n_per_edge,
            "num_faces": int(mesh.faces.shape[0]),
            "device": device,
            "dtype": str(dtype).removeprefix("torch."),
            "threads": torch.get_num_threads(),
            "repeats": repeats,
            "median_ms": statistics.median(times),
            "min_ms": min(times),
            "max_ms": max(times),
            "median_cpu_ms": statistics.median(cpu_times),
            "covered_fraction": float(mask.float().mean()),
        }
    finally:
        torch.set_num_threads(previous_threads)


def main() -> None:
    parser = OneLineArgumentParser(description=__doc__)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--n-per-edge", type=int, default=14)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--float64", action="store_true")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    options = vars(parser.parse_args())
    dtype = torch.float64 if options.pop("float64") else torch.float32
    result = bench_rasterize(**options, dtype=dtype)
    print(
        f"rasterize B={result['batch']} {result['size']}x{result['size']} "
        f"F={result['num_faces']} {result['dtype']} on {result['device']} "
        f"({result['threads']} threads): median {result['median_ms']:.2f} ms "
        f"(min {result['min_ms']:.2f}, max {result['max_ms']:.2f}, "
        f"CPU time {result['median_cpu_ms']:.2f} ms, "
        f"{result['repeats']} runs, coverage {result['covered_fraction']:.2f})"
    )


if __name__ == "__main__":
    main()
