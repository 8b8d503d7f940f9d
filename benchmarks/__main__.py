"""Run every benchmark in one process and print the ratios against their targets.

Usage::

    python -m benchmarks [--json PATH] [--quick] [--out-dir DIR] [--threads T] [--no-gpu]

All CPU figures are taken with ``--threads`` intra-op threads (default 1) and, where the
machine may be shared, from process CPU time: the figures then compare like with like inside
one run whatever else is running. The load average is recorded with every section.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from lightning_canon.command_line import OneLineArgumentParser

TARGETS = {
    "overhead_share": ("<=", 0.10),
    "network_vs_matmul": (">=", 0.40),
    "ransac_speedup": (">=", 10.0),
    "loader_vs_consumption": (">=", 3.0),
}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _section(results: dict[str, Any], name: str, fn: Callable[[], Any]) -> Any:
    start, load = time.perf_counter(), _load()
    value = fn()
    results["sections"][name] = {
        "seconds": round(time.perf_counter() - start, 1),
        "load_before": load,
        "load_after": _load(),
    }
    results[name] = value
    return value


def machine() -> dict[str, Any]:
    """Description of the machine the figures come from."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "threads": torch.get_num_threads(),
    }


# Repeat counts and sizes per run length. "tiny" exists for the smoke test only.
PROFILES: dict[str, dict[str, Any]] = {
    "full": {"matmul": (2048, 5), "step_repeats": 7, "wait_steps": 20, "wahba_repeats": 5,
             "loader_batches": 40, "demo_batch": 8, "demo_repeats": 10, "vit_batch": 2,
             "vit_repeats": 3, "vit_size": 256, "sweep_n": (5, 7, 10, 14, 19), "sweep_batch": 8,
             "sweep_repeats": 5},
    "quick": {"matmul": (2048, 3), "step_repeats": 3, "wait_steps": 6, "wahba_repeats": 3,
              "loader_batches": 10, "demo_batch": 8, "demo_repeats": 3, "vit_batch": 1,
              "vit_repeats": 1, "vit_size": 256, "sweep_n": (5, 7, 10, 14, 19),
              "sweep_batch": 8, "sweep_repeats": 2},
    "tiny": {"matmul": (128, 1), "step_repeats": 1, "wait_steps": 2, "wahba_repeats": 1,
             "loader_batches": 2, "demo_batch": 1, "demo_repeats": 1, "vit_batch": 1,
             "vit_repeats": 1, "vit_size": 64, "sweep_n": (3, 4), "sweep_batch": 1,
             "sweep_repeats": 1},
}  # fmt: skip


def run_all(
    quick: bool = False,
    out_dir: str | Path = "results/benchmarks",
    gpu: bool = True,
    profile: str | None = None,
    data_overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Every benchmark, one after the other, in this process.

    Args:
        quick: fewer repeats (about 1-3 minutes on two shared cores); same as
            ``profile="quick"``.
        out_dir: where the mesh-size plot goes.
        gpu: run the GPU section when CUDA is present.
        profile: ``"full"``, ``"quick"`` or ``"tiny"`` (smoke test); overrides ``quick``.
        data_overrides: ``data.init_args`` of ``configs/demo.yaml`` to replace (e.g. the
            training shards or the batch size).

    Returns:
        dict with ``machine``, ``sections`` (time and load average of each), one entry per
        benchmark and ``ratios`` (name -> value, target, pass).
    """
    from benchmarks.bench_inference import (
        bench_inference,
        bench_mesh_sweep,
        demo_module,
        plot_mesh_sweep,
        vit_s_module,
    )
    from benchmarks.bench_loader import bench_loader
    from benchmarks.bench_step import bench_matmul, bench_step, ensure_data, is_bf16, load_config
    from benchmarks.bench_wahba import bench_ransac_wahba

    sizes = PROFILES[profile or ("quick" if quick else "full")]
    config = load_config()
    config["data"]["init_args"].update(data_overrides or {})
    if not data_overrides or "train_shards" not in data_overrides:
        ensure_data(config)
    data_args = config["data"]["init_args"]
    feature = data_args["crop_size"] // 4  # the demo backbone's finest stride
    results: dict[str, Any] = {"machine": machine(), "profile": profile or
                               ("quick" if quick else "full"), "sections": {}}  # fmt: skip
    results["started"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    size, repeats = sizes["matmul"]
    dtype = torch.bfloat16 if is_bf16(config) else torch.float32  # the network's compute dtype
    _section(results, "matmul", lambda: bench_matmul(size, repeats, dtype))
    step = _section(
        results,
        "step",
        lambda: bench_step(config, repeats=sizes["step_repeats"], wait_steps=sizes["wait_steps"]),
    )
    wahba = _section(
        results,
        "ransac_wahba",
        lambda: bench_ransac_wahba(
            groups=data_args["groups_per_batch"],
            views=data_args["views_per_group"],
            size=feature,
            repeats=sizes["wahba_repeats"],
        ),
    )
    loader = _section(
        results,
        "loader",
        lambda: bench_loader(
            data_args["train_shards"],
            num_workers=data_args["num_workers"],
            batches=sizes["loader_batches"],
            warmup=min(5, sizes["loader_batches"]),
            views_per_group=data_args["views_per_group"],
            groups_per_batch=data_args["groups_per_batch"],
            crop_size=data_args["crop_size"],
            geometric=False,
            photometric=data_args["photometric_aug"],
        ),
    )
    torch.manual_seed(0)
    _section(
        results,
        "inference_demo",
        lambda: bench_inference(
            demo_module(config=config),
            data_args["crop_size"],
            sizes["demo_batch"],
            sizes["demo_repeats"],
        ),  # fmt: skip
    )
    torch.manual_seed(0)
    vit_size = sizes["vit_size"]
    _section(
        results,
        "inference_vit_s",
        lambda: bench_inference(
            vit_s_module(config=config, image_size=vit_size),
            vit_size,
            sizes["vit_batch"],
            sizes["vit_repeats"],
        ),  # fmt: skip
    )
    sweep = _section(
        results,
        "mesh_sweep",
        lambda: bench_mesh_sweep(
            sizes["sweep_n"],
            crop_size=data_args["crop_size"],
            batch=sizes["sweep_batch"],
            repeats=sizes["sweep_repeats"],
            config=config,
        ),  # fmt: skip
    )
    results["mesh_sweep_plot"] = str(plot_mesh_sweep(sweep, Path(out_dir) / "mesh_sweep.png"))
    if gpu and torch.cuda.is_available():
        from benchmarks.bench_gpu import bench_gpu

        _section(results, "gpu", lambda: bench_gpu(vit="s" if quick else "l"))

    consumption = step["consumption_groups_per_s"]
    matmul = results["matmul"]["matmul_cpu_gflops"]
    values = {
        "overhead_share": step["overhead_share"],
        "network_vs_matmul": step["network_gflops"] / matmul,
        "ransac_speedup": wahba["speedup"],
        "loader_vs_consumption": loader["groups_per_s"] / consumption,
        "loader_cpu_bound_vs_consumption": loader["cpu_bound_groups_per_s"] / consumption,
    }
    results["ratios"] = {}
    for name, value in values.items():
        op, target = TARGETS.get(name, TARGETS.get(name.replace("_cpu_bound", ""), (None, None)))
        ok = None if op is None else (value <= target if op == "<=" else value >= target)
        results["ratios"][name] = {"value": value, "target": f"{op} {target}", "pass": ok}
    results["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    return results


def _pass(ok: bool | None) -> str:
    return "" if ok is None else ("yes" if ok else "NO")


def format_table(results: dict[str, Any]) -> str:
    """The figures of :func:`run_all` as a markdown table (ratios first, then the details)."""
    m = results["machine"]
    step = results["step"]
    lines = [
        f"Machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']}, {m['threads']} intra-op "
        f"thread(s){', GPU ' + m['cuda'] if m['cuda'] else ''}; started {results['started']}.",
        "",
        "| figure | value | target | pass |",
        "|---|---|---|---|",
    ]
    r = results["ratios"]
    lines += [
        f"| beside-network share of the demo step | {r['overhead_share']['value']:.1%} "
        f"| {r['overhead_share']['target']} | {_pass(r['overhead_share']['pass'])} |",
        f"| network FLOP/s / {results['matmul'].get('dtype', 'float32')} matmul FLOP/s "
        f"| {r['network_vs_matmul']['value']:.1%} "
        f"({step['network_gflops']:.1f} / {results['matmul']['matmul_cpu_gflops']:.1f} GFLOP/s)"
        f" | {r['network_vs_matmul']['target']} | {_pass(r['network_vs_matmul']['pass'])} |",
        f"| batched / per-sequence RANSAC Wahba | {r['ransac_speedup']['value']:.1f}x "
        f"({1e3 * results['ransac_wahba']['batched_s']:.1f} vs "
        f"{1e3 * results['ransac_wahba']['loop_s']:.0f} ms) | {r['ransac_speedup']['target']} "
        f"| {_pass(r['ransac_speedup']['pass'])} |",
        f"| loader / consumption (wall) | {r['loader_vs_consumption']['value']:.1f}x "
        f"({results['loader']['groups_per_s']:.0f} vs "
        f"{step['consumption_groups_per_s']:.1f} groups/s) "
        f"| {r['loader_vs_consumption']['target']} | {_pass(r['loader_vs_consumption']['pass'])} |",
        f"| loader / consumption (CPU-bound, one idle core per worker) "
        f"| {r['loader_cpu_bound_vs_consumption']['value']:.1f}x "
        f"({results['loader']['cpu_bound_groups_per_s']:.0f} groups/s) | >= 3.0 "
        f"| {_pass(r['loader_cpu_bound_vs_consumption']['pass'])} |",
        "",
        f"Demo step (B={step['images'][0]} groups x K={step['images'][1]} views, "
        f"{step['images'][3]} px, M={step['cos_logits'][1]}, {step.get('precision', '32-true')}; "
        f"CPU ms, median; data wait is wall "
        f"time with {step['num_workers']} worker(s)):",
        "",
        "| part | ms | share |",
        "|---|---|---|",
    ]
    for name, ms in step["ms"].items():
        lines.append(f"| {name} | {ms:.1f} | {step['share'][name]:.1%} |")
    lines.append(f"| sum (whole compute_losses + backward alone: {step['full_step_ms']:.0f}) "
                 f"| {step['step_ms']:.1f} | 100% |")  # fmt: skip
    lines += [
        "",
        "Inference on CPU (random weights; PnP share is an upper bound, see docs):",
        "",
        "| network | crop | M | images/s | ms/image | PnP share |",
        "|---|---|---|---|---|---|",
    ]
    for name, key in (("demo CNN", "inference_demo"), ("ViT-S/16 + paper head", "inference_vit_s")):
        x = results[key]
        lines.append(
            f"| {name} | {x['crop_size']} | {x['num_vertices']} | {x['images_per_s']:.2f} "
            f"| {x['ms_per_image']:.1f} | {x['pnp_share']:.1%} |"
        )
    lines += ["", "Inference time against mesh size (demo network):", "",
              "| n per edge | M | ms/image | PnP ms/image |", "|---|---|---|---|"]  # fmt: skip
    for x in results["mesh_sweep"]:
        lines.append(
            f"| {x['n_per_edge']} | {x['num_vertices']} | {x['ms_per_image']:.1f} "
            f"| {x['pnp_ms_per_image']:.2f} |"
        )
    if "gpu" in results:
        g = results["gpu"]
        lines += [
            "",
            f"GPU ({g['device']}, ViT-{g['vit'].upper()}, bf16): step {g['step_ms']:.0f} ms "
            f"({g['step_images_per_s']:.0f} crops/s, peak {g['peak_memory_gib']:.1f} GiB), "
            f"rasterize {g['rasterize']['median_ms']:.2f} ms, inference "
            f"{g['inference']['images_per_s']:.0f} images/s at M={g['inference']['num_vertices']}",
        ]
    lines += ["", "Load average (1, 5, 15 min) per section: "
              + "; ".join(f"{k} {v['load_before'][0]:.2f}->{v['load_after'][0]:.2f}"
                          for k, v in results["sections"].items())]  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point; returns the results dict."""
    parser = OneLineArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    parser.add_argument("--quick", action="store_true", help="fewer repeats (~2-3 min on 2 cores)")
    parser.add_argument("--out-dir", default="results/benchmarks", help="where plots go")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--no-gpu", action="store_true", help="skip the CUDA section")
    parser.add_argument(
        "--train-shards",
        default=None,
        help="training shards to read instead of the demo config's (e.g. a private copy "
        "while another job regenerates data/synthetic_demo)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    overrides = {"train_shards": args.train_shards} if args.train_shards else None
    results = run_all(
        quick=args.quick, out_dir=args.out_dir, gpu=not args.no_gpu, data_overrides=overrides
    )
    print(format_table(results))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(results, indent=2, default=str))
    return results


if __name__ == "__main__":
    main()
