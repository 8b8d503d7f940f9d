"""``torch.compile`` of the network against eager: compile time and steady-state step time.

Run: ``python -m benchmarks.bench_compile [--repeats 20] [--threads 1] [--json PATH]``.

Two copies of the demo module (``configs/demo.yaml``, same random weights), one built with
``compile_network=True``. Each times the network forward + backward with fixed upstream
gradients (``bench_step``'s ``network`` part) on a batch of random crops of the demo's size
(B groups x K views). The compiled copy's first calls, which compile the no-grad forward
(validation's), the training forward and its backward, are timed alone (wall time: the
compiler's worker processes do not show in this process's CPU time). After ``warmup`` further
calls each, the two are timed alternately, ``repeats`` times each, as process CPU time (one
intra-op thread by default, so that CPU time is the single-core time however loaded the
machine), and the medians compared.
"""

from __future__ import annotations

import copy
import json
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from benchmarks.bench_step import _network_pass, build_module, load_config
from lightning_canon.command_line import OneLineArgumentParser


def bench_compile(
    config: dict[str, Any] | None = None,
    repeats: int = 20,
    warmup: int = 3,
    groups: int | None = None,
    views: int | None = None,
    crop_size: int | None = None,
    compile_args: dict[str, Any] | bool = True,
    seed: int = 0,
) -> dict[str, Any]:
    """Compiled vs eager network forward + backward of the demo module on the CPU.

    Args:
        config: parsed training config; ``None`` reads ``configs/demo.yaml``.
        repeats: timed calls of each (median).
        warmup: untimed calls of each after the compiled copy's first call.
        groups, views, crop_size: the batch (default: the config's data settings).
        compile_args: ``CanonModule(compile_network=...)``.
        seed: torch seed of the weights and the images.

    Returns:
        dict: ``compile_s`` (wall time of the compiling calls), ``eager_ms``,
        ``compiled_ms`` (medians of process CPU ms), ``speedup`` (eager / compiled),
        ``max_abs_diff`` of the outputs (cos and mask logits) and ``max_abs_output``,
        ``images`` (N, 3, S, S), ``threads``, ``repeats``.
    """
    config = config or load_config()
    data = config["data"]["init_args"]
    groups = groups or data["groups_per_batch"]
    views = views or data["views_per_group"]
    crop_size = crop_size or data["crop_size"]
    torch.manual_seed(seed)
    eager = build_module(config).train()
    compiled = build_module(config, compile_network=compile_args).train()
    compiled.load_state_dict(copy.deepcopy(eager.state_dict()))
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(groups * views, 3, crop_size, crop_size, generator=g)

    run_eager = _network_pass(eager, images)
    start = time.perf_counter()
    run_compiled = _network_pass(compiled, images)  # compiles the no-grad forward
    run_compiled()  # compiles the training forward and its backward
    compile_s = time.perf_counter() - start

    # Outputs after the same (zero) number of optimiser steps: equal weights, equal inputs.
    # BatchNorm in train mode normalises by the batch statistics, so both see the same maths.
    with torch.no_grad():
        a, b = eager(images), compiled(images)
    diff = max(float((a[k] - b[k]).abs().max()) for k in ("cos_logits", "mask_logits"))
    scale = max(float(a[k].abs().max()) for k in ("cos_logits", "mask_logits"))

    for _ in range(warmup):
        run_eager()
        run_compiled()
    times: dict[str, list[float]] = {"eager": [], "compiled": []}
    for _ in range(repeats):
        for name, fn in (("eager", run_eager), ("compiled", run_compiled)):
            t0 = time.process_time()
            fn()
            times[name].append(1e3 * (time.process_time() - t0))
    eager_ms = statistics.median(times["eager"])
    compiled_ms = statistics.median(times["compiled"])
    return {
        "compile_s": compile_s,
        "eager_ms": eager_ms,
        "compiled_ms": compiled_ms,
        "speedup": eager_ms / compiled_ms,
        "max_abs_diff": diff,
        "max_abs_output": scale,
        "images": list(images.shape),
        "threads": torch.get_num_threads(),
        "repeats": repeats,
        "torch": torch.__version__,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point; prints one line and returns the figures."""
    parser = OneLineArgumentParser(
        prog="python -m benchmarks.bench_compile", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    r = bench_compile(repeats=args.repeats, warmup=args.warmup)
    print(
        f"demo network forward + backward, {r['images'][0]} crops of {r['images'][2]} px, "
        f"{r['threads']} thread(s), torch {r['torch']}: eager {r['eager_ms']:.1f} ms, compiled "
        f"{r['compiled_ms']:.1f} ms (CPU, median of {r['repeats']}): {r['speedup']:.2f}x; "
        f"compiling {r['compile_s']:.0f} s (wall); outputs differ by {r['max_abs_diff']:.1e} "
        f"(largest {r['max_abs_output']:.1f})"
    )
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(r, indent=2))
    return r


if __name__ == "__main__":
    main()
