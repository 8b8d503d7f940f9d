"""Single-image inference speed on CPU (network + readout + PnP), and its growth with M.

:func:`bench_inference` times ``CanonModule.predict_pose`` on a batch of crops and, through a
timing wrapper around the module's ``solve_pnp_batch`` (installed for the call only), the
share of that time spent in PnP + RANSAC. Random weights: an untrained network predicts a
noisy mask and scattered vertices, so RANSAC often runs to its iteration cap; PnP times are
then an upper bound of a trained network's.

:func:`bench_mesh_sweep` repeats this for cube meshes with n = 5, 7, 10, 14, 19 points per
edge (M = 6 n^2 - 12 n + 8 = 98 ... 1946), the runtime axis of the paper's accuracy-runtime
figure, and :func:`plot_mesh_sweep` draws it.
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
import yaml

from benchmarks.bench_step import build_module, load_config

MESH_SWEEP_N = (5, 7, 10, 14, 19)


def cube_vertex_count(n_per_edge: int) -> int:
    """M = 6 n^2 - 12 n + 8 vertices of the subdivided cube."""
    return 6 * n_per_edge**2 - 12 * n_per_edge + 8


_VIT_S_NET = """
class_path: lightning_canon.models.CanonNet
init_args:
  backbone:
    class_path: lightning_canon.models.TinyViTBackbone
    init_args: {patch_size: 16, embed_dim: 384, depth: 12, num_heads: 6, layers: [3, 6, 9, 11]}
  pyramid: vit
"""


def vit_s_net_config(num_vertices: int, image_size: int = 256) -> dict[str, Any]:
    """A CanonNet config with a random ViT-S/16 backbone (embed 384, depth 12, heads 6).

    The neck and mesh decoder keep the paper's sizes (docs/design.md section 6): 512-channel 64x64
    map for a 256 crop, 6 decoder layers, FFN 2048, 8 heads.
    """
    net = yaml.safe_load(_VIT_S_NET)
    net["init_args"]["backbone"]["init_args"]["image_size"] = image_size
    net["init_args"]["num_vertices"] = num_vertices
    return net


@contextlib.contextmanager
def _timed_pnp(times: list[float], clock: Callable[[], float]) -> Iterator[None]:
    """Wrap ``lightning_canon.training.module.solve_pnp_batch`` to record its ``clock`` time."""
    import lightning_canon.training.module as module_mod

    original = module_mod.solve_pnp_batch

    def timed(*args: Any, **kwargs: Any):
        start = clock()
        try:
            return original(*args, **kwargs)
        finally:
            times.append(clock() - start)

    module_mod.solve_pnp_batch = timed
    try:
        yield
    finally:
        module_mod.solve_pnp_batch = original


def crops_and_intrinsics(
    batch: int, size: int, device: str | torch.device = "cpu", seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random (N, 3, S, S) crops in [0, 1] and pinhole K (focal 1.6 S, centred)."""
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, 3, size, size, generator=g).to(device)
    f = 1.6 * size
    K = torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])
    return images, K.expand(batch, 3, 3).contiguous().to(device)


def bench_inference(
    module, crop_size: int, batch: int = 8, repeats: int = 3, device: str = "cpu"
) -> dict[str, float]:
    """Images per second of ``predict_pose`` and the PnP share of its time.

    Args:
        module: a ``CanonModule`` (put in eval mode here).
        crop_size: crop side S.
        batch: crops per ``predict_pose`` call.
        repeats: timed calls (median) after one warm-up call.
        device: where the network runs (PnP always runs on the CPU). On the CPU the clock is
            process CPU time (robust to other jobs on a shared machine; with one intra-op
            thread it is the single-core time), on a GPU wall time after synchronising.

    Returns:
        ``images_per_s``, ``ms_per_image``, ``pnp_ms_per_image``, ``pnp_share``, ``batch``,
        ``crop_size``, ``num_vertices``, ``ok_fraction``.
    """
    module = module.to(device).eval()
    images, K = crops_and_intrinsics(batch, crop_size, device)
    module.predict_pose(images, K)
    clock = time.process_time if str(device) == "cpu" else time.perf_counter
    totals, pnps, oks = [], [], []
    for _ in range(repeats):
        pnp: list[float] = []
        if str(device) != "cpu":
            torch.cuda.synchronize()
        start = clock()
        with _timed_pnp(pnp, clock):
            out = module.predict_pose(images, K)
        totals.append(clock() - start)
        pnps.append(sum(pnp))
        oks.append(float(out["ok"].float().mean()))
    total = statistics.median(totals)
    pnp_s = statistics.median(pnps)
    return {
        "images_per_s": batch / total,
        "ms_per_image": 1e3 * total / batch,
        "pnp_ms_per_image": 1e3 * pnp_s / batch,
        "pnp_share": pnp_s / total,
        "batch": batch,
        "crop_size": crop_size,
        "num_vertices": module.num_vertices,
        "ok_fraction": statistics.fmean(oks),
    }


def demo_module(n_per_edge: int | None = None, config: dict[str, Any] | None = None):
    """The demo ``CanonModule`` (random weights), optionally with another cube subdivision."""
    config = config or load_config()
    if n_per_edge is None:
        return build_module(config)
    net = dict(config["model"]["init_args"]["net"])
    net["init_args"] = {**net["init_args"], "num_vertices": cube_vertex_count(n_per_edge)}
    return build_module(config, net=net, n_per_edge=n_per_edge)


def vit_s_module(n_per_edge: int = 14, image_size: int = 256, config: dict[str, Any] | None = None):
    """A ``CanonModule`` with the ViT-S network of :func:`vit_s_net_config` (random weights)."""
    config = config or load_config()
    net = vit_s_net_config(cube_vertex_count(n_per_edge), image_size)
    return build_module(config, net=net, n_per_edge=n_per_edge)


def bench_mesh_sweep(
    n_values: Sequence[int] = MESH_SWEEP_N,
    crop_size: int = 64,
    batch: int = 8,
    repeats: int = 3,
    config: dict[str, Any] | None = None,
) -> list[dict[str, float]]:
    """:func:`bench_inference` of the demo network for cubes of ``n_values`` points per edge."""
    rows = []
    for n in n_values:
        torch.manual_seed(0)
        row = bench_inference(demo_module(n, config), crop_size, batch, repeats)
        row["n_per_edge"] = n
        rows.append(row)
    return rows


def plot_mesh_sweep(rows: Sequence[dict[str, float]], path: str | Path) -> Path:
    """Plot inference time per image against M (total and PnP) into a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    M = [r["num_vertices"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(M, [r["ms_per_image"] for r in rows], "o-", label="total (network + readout + PnP)")
    ax.plot(M, [r["pnp_ms_per_image"] for r in rows], "s--", label="PnP + RANSAC")
    for r in rows:
        ax.annotate(f"n={int(r['n_per_edge'])}", (r["num_vertices"], r["ms_per_image"]),
                    textcoords="offset points", xytext=(3, 4), fontsize=7)  # fmt: skip
    ax.set_xlabel("mesh vertices M")
    ax.set_ylabel("ms per image (CPU)")
    ax.set_title(f"Demo network, {int(rows[0]['crop_size'])} px crops")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
