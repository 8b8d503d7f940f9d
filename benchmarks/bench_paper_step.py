"""CPU time of one training step of the paper-size network.

Run: ``python -m benchmarks.bench_paper_step``.

The paper's step (ViT-L/16 at 256 px, UPerNet 512, 6 decoder layers, M = 1016) on one group of
K views of synthetic crops, timed once after one warm-up step: ``compute_losses`` (network,
alignment, renders, labels, losses) + backward. No DINOv3 weights exist here, so the backbone is
a randomly initialised ViT-L/16 of the same size (:mod:`benchmarks.bench_gpu`), fully trainable:
its backward also computes the weight gradients that the paper's frozen backbone + LoRA skips,
so the figure is an upper bound. The paper's per-GPU batch is 8 groups: the script reports the
per-image time and that batch's linear extrapolation.
"""

from __future__ import annotations

import time

import torch

from benchmarks.bench_gpu import _module, synthetic_batch
from lightning_canon.command_line import OneLineArgumentParser


def bench_paper_step(vit: str = "l", groups: int = 1, views: int = 4, image_size: int = 256,
                     n_per_edge: int = 14, threads: int | None = None) -> dict:  # fmt: skip
    """One timed step (after one warm-up) of the paper-size module on CPU; see module docs."""
    if threads is not None:
        torch.set_num_threads(threads)
    module = _module(vit, n_per_edge, image_size).train()
    batch = synthetic_batch(groups, views, image_size, "cpu")

    def step() -> None:
        module.net.zero_grad(set_to_none=True)
        module.compute_losses(batch)["loss"].backward()

    step()
    wall, cpu = time.perf_counter(), time.process_time()
    step()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    images = groups * views
    return {
        "vit": vit,
        "images": images,
        "threads": torch.get_num_threads(),
        "wall_s": wall,
        "cpu_s": cpu,
        "wall_s_per_image": wall / images,
        "paper_batch_wall_s": wall / images * 32,
    }


def main() -> None:
    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vit", default="l", choices=["s", "l"])
    parser.add_argument("--groups", type=int, default=1)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    r = bench_paper_step(args.vit, args.groups, args.views, threads=args.threads)
    print(
        f"paper-size step, ViT-{r['vit'].upper()}/16 256 px, M=1016, {r['images']} images, "
        f"{r['threads']} threads: {r['wall_s']:.1f} s wall ({r['cpu_s']:.1f} s CPU), "
        f"{r['wall_s_per_image']:.2f} s/image; the paper's 32-image batch: "
        f"~{r['paper_batch_wall_s']:.0f} s (linear extrapolation)"
    )


if __name__ == "__main__":
    main()
