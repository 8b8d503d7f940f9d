"""The demo training step broken down, the network's achieved FLOP/s, and the matmul peak.

The step is measured from the outside, on a real batch of the real DataModule at the demo
settings (``configs/demo.yaml``), with the host allocator set up as ``train.py`` sets it
(:func:`lightning_canon.host_memory.retain_freed_memory`), by calling the pieces
``CanonModule.compute_losses`` is made of, each timed alone as the median of ``repeats`` runs
of process CPU time (one intra-op thread by default, so that CPU time equals the single-core
time however loaded the machine):

- ``network``: ``net(images, vertices)`` forward, then backward from the two outputs with fixed
  upstream gradients (the loss's own backward is in ``labels_loss``);
- ``alignment``: ``aligner(...)`` (matched directions + batched RANSAC Wahba), given the
  step's softmax summary (computed once, shared with the loss, and timed in ``labels_loss``);
- ``rasterize``: the two renders of the step (SfM cameras, aligned cameras);
- ``labels_loss``: the shared softmax summary, ``nearest_vertex`` labels,
  correspondence CE and mask loss, forward and backward down to the network outputs;
- ``optimizer``: gradient clipping and one step of the module's AdamW (``make_optimizer``);
- ``data_wait``: wall time the step blocks in ``next(loader)`` while a real loop of full steps
  runs with the demo's loader workers.

``full_step`` times ``compute_losses`` + backward as a whole, a check on the sum of the parts.

The forward passes run at the config's precision as Lightning runs them: under CPU bf16
autocast for ``trainer.precision: bf16-mixed`` (:func:`autocast_of`), backward passes outside it.
"""

from __future__ import annotations

import functools
import importlib
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from lightning_canon.host_memory import retain_freed_memory

DEMO_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"


def instantiate(node: Any) -> Any:
    """Build objects from a LightningCLI-style ``class_path`` / ``init_args`` tree.

    Args:
        node: a parsed YAML node; dicts with ``class_path`` become instances (their
            ``init_args`` built recursively), other dicts and lists are built element-wise.

    Returns:
        The built object.
    """
    if isinstance(node, dict) and "class_path" in node:
        module, name = node["class_path"].rsplit(".", 1)
        cls = getattr(importlib.import_module(module), name)
        return cls(**{k: instantiate(v) for k, v in (node.get("init_args") or {}).items()})
    if isinstance(node, dict):
        return {k: instantiate(v) for k, v in node.items()}
    if isinstance(node, list):
        return [instantiate(v) for v in node]
    return node


def load_config(path: str | Path = DEMO_CONFIG) -> dict[str, Any]:
    """Parse a training config (YAML) into a dict, with the ``base:`` chain it names under it.

    Sections merge key by key, lists are replaced and so is a class whose ``class_path``
    changes, as jsonargparse does (enough for the ``model`` and ``data`` sections used here;
    ``train.py fit --print_config`` gives the exact resolved run).
    """
    from lightning_canon.config_files import config_stack, read_config

    def merge(base: dict[str, Any], diff: dict[str, Any]) -> dict[str, Any]:
        merged = dict(base)
        for key, value in diff.items():
            old = merged.get(key)
            both = isinstance(value, dict) and isinstance(old, dict)
            both = both and value.get("class_path", old.get("class_path")) == old.get("class_path")
            merged[key] = merge(old, value) if both else value
        return merged

    config: dict[str, Any] = {}
    for file in config_stack(path):
        config = merge(config, read_config(file)[0])
    return config


def build_module(config: dict[str, Any], **model_overrides: Any) -> torch.nn.Module:
    """The config's ``CanonModule`` (random initialisation), ``model.init_args`` overridden."""
    model = dict(config["model"])
    model["init_args"] = {**model["init_args"], **model_overrides}
    net = model["init_args"].get("net")
    if isinstance(net, dict) and "class_path" in net:
        # As under train.py: the module calls the network's class with its mesh's num_vertices.
        module, name = net["class_path"].rsplit(".", 1)
        cls = getattr(importlib.import_module(module), name)
        net_args = instantiate(net.get("init_args") or {})
        model["init_args"]["net"] = functools.partial(cls, **net_args)
    return instantiate(model)


def ensure_data(config: dict[str, Any]) -> None:
    """Generate the config's synthetic dataset if its training shards are missing.

    The same ``prepare_data`` that ``train.py fit`` runs (no-op when the shards exist).
    """
    instantiate(config["data"]).prepare_data()


def build_datamodule(config: dict[str, Any], **overrides: Any):
    """The config's DataModule for the training stream only (no synthetic generation, no
    evaluation shards), ``data.init_args`` overridden."""
    data = dict(config["data"])
    args = {k: v for k, v in data["init_args"].items() if k != "synthetic"}
    # Only the training stream is timed: evaluation shards need not exist.
    args.update(val_shards=None, mapping_shards=None, heldout_shards=None)
    args.update(overrides)
    dm = instantiate({"class_path": data["class_path"], "init_args": args})
    dm.setup("fit")
    return dm


def is_bf16(config: dict[str, Any]) -> bool:
    """Whether the config trains at bf16 mixed precision."""
    return str(config.get("trainer", {}).get("precision")) in ("bf16-mixed", "bf16")


def autocast_of(config: dict[str, Any] | None) -> Callable[[], Any]:
    """A factory of the autocast context the config's forward passes run in (none: disabled)."""
    enabled = config is not None and is_bf16(config)
    return functools.partial(torch.autocast, "cpu", dtype=torch.bfloat16, enabled=enabled)


def median_cpu_ms(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median process CPU time of ``fn()`` in milliseconds, after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.process_time()
        fn()
        times.append(1e3 * (time.process_time() - start))
    return statistics.median(times)


def bench_matmul(
    size: int = 2048, repeats: int = 3, dtype: torch.dtype = torch.float32
) -> dict[str, float]:
    """Plain matrix-multiply FLOP/s of this machine at the current thread count.

    Args:
        size: side of the square matrices.
        dtype: their dtype (the network's compute dtype: float32, or bfloat16 at bf16-mixed).
        repeats: timed products (median; CPU time divided by the thread count is not used:
            with one thread, process CPU time is the single-core time).

    Returns:
        ``matmul_gflops`` (from wall time), ``matmul_cpu_gflops`` (from process CPU time, per
        thread), ``size``, ``threads``.
    """
    g = torch.Generator().manual_seed(0)
    a = torch.randn(size, size, generator=g).to(dtype)
    b = torch.randn(size, size, generator=g).to(dtype)
    a @ b
    wall, cpu = [], []
    for _ in range(repeats):
        start, cpu_start = time.perf_counter(), time.process_time()
        a @ b
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - cpu_start)
    flops = 2.0 * size**3
    threads = torch.get_num_threads()
    return {
        "matmul_gflops": flops / statistics.median(wall) / 1e9,
        "matmul_cpu_gflops": flops * threads / statistics.median(cpu) / 1e9,
        "size": size,
        "threads": threads,
        "dtype": str(dtype).removeprefix("torch."),
    }


def _network_pass(
    module, images: torch.Tensor, autocast: Callable[[], Any] | None = None
) -> Callable[[], None]:
    """Forward (inside ``autocast()``) + backward of the network alone, with fixed upstream
    gradients."""
    autocast = autocast or autocast_of(None)
    with torch.no_grad(), autocast():
        out = module(images)
    g = torch.Generator().manual_seed(0)
    grad_cos = torch.randn(out["cos_logits"].shape, generator=g) * 1e-3
    grad_mask = torch.randn(out["mask_logits"].shape, generator=g) * 1e-3

    def run() -> None:
        module.net.zero_grad(set_to_none=True)
        with autocast():
            out = module(images)
        torch.autograd.backward(
            [out["cos_logits"], out["mask_logits"]],
            [grad_cos.to(out["cos_logits"].dtype), grad_mask.to(out["mask_logits"].dtype)],
        )

    return run


def count_network_flops(
    module, images: torch.Tensor, autocast: Callable[[], Any] | None = None
) -> int:
    """FLOPs of one network forward + backward (``FlopCounterMode``: matmuls, convs, attention)."""
    run = _network_pass(module, images, autocast)
    with FlopCounterMode(display=False) as counter:
        run()
    return int(counter.get_total_flops())


def step_parts(
    module, batch: dict[str, Any], autocast: Callable[[], Any] | None = None
) -> dict[str, Callable[[], object]]:
    """Callables for the pieces of ``CanonModule.compute_losses`` on one batch.

    Mirrors the module's step (docs/design.md sections 7-8): every callable runs one piece on
    inputs the earlier pieces produced once, here, so each can be timed alone.

    Args:
        module: a ``CanonModule`` in train mode.
        batch: a collated training batch (``lightning_canon.data.schema`` keys).
        autocast: factory of the forward passes' autocast context (:func:`autocast_of`).

    Returns:
        dict of zero-argument callables: ``network``, ``alignment``, ``rasterize``,
        ``labels_loss``, ``full_step``.
    """
    from lightning_canon.data import schema
    from lightning_canon.geometry.mesh import nearest_vertex
    from lightning_canon.geometry.pnp import feature_grid_intrinsics
    from lightning_canon.losses import correspondence_loss, mask_loss, softmax_summary
    from lightning_canon.training.alignment import aligned_cameras, valid_on_grid

    autocast = autocast or autocast_of(None)
    images = batch[schema.BATCH_IMAGE]
    B, V, _, H, W = images.shape
    flat_images = images.flatten(0, 1)  # (B*V, 3, H, W)
    with torch.no_grad(), autocast():
        out = module(flat_images)
    cos = out["cos_logits"]  # (B*V, M, h, w)
    M, h, w = cos.shape[1:]
    K_feat = feature_grid_intrinsics(batch[schema.BATCH_K].flatten(0, 1).float(), (H, W), (h, w))
    valid = valid_on_grid(batch[schema.BATCH_VALID].flatten(0, 1), (h, w))
    R_cam_seq = batch[schema.BATCH_R].float()
    t = batch[schema.BATCH_T].flatten(0, 1).float()
    seq = module._render(K_feat, R_cam_seq.flatten(0, 1), t, (h, w))
    # The step computes one softmax summary, for the loss (timed there) and the alignment.
    summary = softmax_summary(cos, module.tau, module.vertices, argmax=False)

    def alignment():
        # A step past the aligner's start_step: the steady state, RANSAC included.
        return module.aligner(
            cos.view(B, V, M, h, w),
            module.tau,
            module.vertices,
            seq.points.view(B, V, h, w, 3),
            (seq.mask & valid).view(B, V, h, w),
            step=module.aligner.start_step,
            summary=summary,
        )

    align = alignment()
    R_cam_cube = aligned_cameras(R_cam_seq, align.R_cube_seq).flatten(0, 1)
    cube = module._render(K_feat, R_cam_cube, t, (h, w))

    def rasterize_both():
        module._render(K_feat, R_cam_seq.flatten(0, 1), t, (h, w))
        return module._render(K_feat, R_cam_cube, t, (h, w))

    hp = module.hparams

    def labels_loss():
        labels = nearest_vertex(cube.points, module.vertices)
        supervised = cube.mask & valid
        cos_leaf = cos.detach().requires_grad_()
        mask_leaf = out["mask_logits"].detach().requires_grad_()
        shared = softmax_summary(cos_leaf, module.tau, module.vertices, argmax=False)
        corr = correspondence_loss(cos_leaf, labels, supervised, module.tau, summary=shared)
        msk = mask_loss(
            mask_leaf,
            cube.mask,
            valid,
            band_width=hp.mask_band_width,
            border=hp.mask_border,
            other_weight=hp.mask_other_weight,
        )
        loss = hp.corr_weight * corr["corr_ce"] + hp.mask_weight * msk["loss"]
        loss.backward()
        return loss

    def full_step():
        module.net.zero_grad(set_to_none=True)
        with autocast():
            loss = module.compute_losses(batch)["loss"]
        loss.backward()

    return {
        "network": _network_pass(module, flat_images, autocast),
        "alignment": alignment,
        "rasterize": rasterize_both,
        "labels_loss": labels_loss,
        "full_step": full_step,
    }


def _optimizer_step(module) -> Callable[[], None]:
    params = [p for p in module.net.parameters() if p.requires_grad]
    for p in params:
        p.grad = torch.zeros_like(p)
    optimizer = module.make_optimizer()  # the training optimiser (groups, fused or not)
    for group in optimizer.param_groups:
        group["lr"] = 1e-12

    def run() -> None:
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()

    return run


def measure_data_wait(
    module, loader, steps: int, warmup: int = 2, autocast: Callable[[], Any] | None = None
) -> dict[str, float]:
    """Wall time blocked in ``next(loader)`` while full training steps run in between.

    Args:
        module: the ``CanonModule`` (its ``compute_losses`` + backward is the consumer).
        loader: the training DataLoader (its workers run concurrently with the steps).
        steps: timed steps after ``warmup`` (worker start-up excluded).
        warmup: untimed steps first.
        autocast: factory of the steps' autocast context (:func:`autocast_of`).

    Returns:
        ``data_wait_ms`` (median), ``data_wait_mean_ms``, ``loop_step_ms`` (median wall time of
        wait + step), ``steps``.
    """
    autocast = autocast or autocast_of(None)
    iterator = iter(loader)
    waits, loops = [], []
    for i in range(warmup + steps):
        start = time.perf_counter()
        batch = next(iterator)
        waited = time.perf_counter() - start
        module.net.zero_grad(set_to_none=True)
        with autocast():
            loss = module.compute_losses(batch)["loss"]
        loss.backward()
        if i >= warmup:
            waits.append(1e3 * waited)
            loops.append(1e3 * (time.perf_counter() - start))
    return {
        "data_wait_ms": statistics.median(waits),
        "data_wait_mean_ms": statistics.fmean(waits),
        "loop_step_ms": statistics.median(loops),
        "steps": steps,
    }


def bench_step(
    config: dict[str, Any] | None = None,
    repeats: int = 5,
    wait_steps: int = 8,
    num_workers: int | None = None,
    data_overrides: dict[str, Any] | None = None,
    model_overrides: dict[str, Any] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """The demo training step broken down, plus the network's FLOP count.

    Args:
        config: parsed training config; ``None`` reads ``configs/demo.yaml``.
        repeats: timed runs per piece (median).
        wait_steps: steps of the data-wait loop (0 skips it).
        num_workers: loader workers (default: the config's).
        data_overrides: extra ``data.init_args`` (e.g. smaller batches in tests).
        model_overrides: extra ``model.init_args``.
        seed: torch seed of the random initialisation.

    Returns:
        dict: ``ms`` (per piece, CPU ms, plus ``data_wait`` wall ms), ``share`` (each piece over
        their sum), ``overhead_share`` (everything beside network and optimiser),
        ``network_flops``, ``network_gflops`` (achieved, from the network's CPU time and the
        thread count), ``groups_per_step``, ``consumption_groups_per_s``, ``full_step_ms``,
        ``threads``, ``precision``, batch shapes.
    """
    config = config or load_config()
    retain_freed_memory()  # as train.py runs the step
    torch.manual_seed(seed)
    module = build_module(config, **(model_overrides or {}))
    module.train()
    overrides = dict(data_overrides or {})
    if num_workers is not None:
        overrides["num_workers"] = num_workers
    dm = build_datamodule(config, **{**overrides, "num_workers": 0})
    batch = next(iter(dm.train_dataloader()))
    autocast = autocast_of(config)
    parts = step_parts(module, batch, autocast)
    ms = {name: median_cpu_ms(fn, repeats) for name, fn in parts.items()}
    ms["optimizer"] = median_cpu_ms(_optimizer_step(module), repeats)
    full_step_ms = ms.pop("full_step")
    flat_images = batch["image"].flatten(0, 1)
    flops = count_network_flops(module, flat_images, autocast)
    if wait_steps > 0:
        loader_dm = build_datamodule(config, **overrides)
        wait = measure_data_wait(
            module, loader_dm.train_dataloader(), wait_steps, autocast=autocast
        )
        ms["data_wait"] = wait["data_wait_ms"]
    else:
        wait = {}
        ms["data_wait"] = 0.0
    total = sum(ms.values())
    share = {k: v / total for k, v in ms.items()}
    overhead = 1.0 - share["network"] - share["optimizer"]
    threads = torch.get_num_threads()
    groups = int(batch["image"].shape[0])
    step_s = total / 1e3
    return {
        "ms": ms,
        "share": share,
        "step_ms": total,
        "full_step_ms": full_step_ms,
        "overhead_share": overhead,
        "network_flops": flops,
        "network_gflops": flops * threads / (ms["network"] / 1e3) / 1e9,
        "groups_per_step": groups,
        "consumption_groups_per_s": groups / step_s,
        "images": list(batch["image"].shape),
        "cos_logits": [int(flat_images.shape[0]), module.num_vertices],
        "threads": threads,
        "precision": "bf16-mixed" if is_bf16(config) else "32-true",
        "data_wait": wait,
        "num_workers": overrides.get("num_workers", config["data"]["init_args"]["num_workers"]),
    }
