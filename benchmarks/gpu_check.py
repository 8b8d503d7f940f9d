"""Check the GPU paths on a CUDA machine and write a JSON + markdown summary.

Run: ``python -m benchmarks.gpu_check --out DIR [--steps 50] [--groups 8] [--views 4]``.

Sections, each run whatever the others gave (a failure is recorded with its error and the exit
code is 1):

- ``bench``: the GPU section of ``python -m benchmarks`` (:func:`benchmarks.bench_gpu.bench_gpu`:
  a bf16 step of the paper-size network with a random ``TinyViTBackbone`` ViT-L/16, the
  rasteriser, ``predict_pose`` images per second);
- ``train``: a short Lightning training run of the paper's module (``configs/paper.yaml``:
  DINOv3 ViT-L/16 with LoRA, frozen, UPerNet 512, 6 decoder layers, M = 1016) at
  ``precision: bf16-mixed`` and ``gradient_clip_val`` 1, on synthetic batches of ``groups`` x
  ``views`` crops of 256 px (8 x 4 = the paper's 32 crops per GPU), RANSAC alignment from the
  first step: median step time (``on_train_batch_start`` to ``on_train_batch_end``, CUDA
  synchronised, after 5 warm-up steps), peak memory (``torch.cuda.max_memory_allocated``),
  losses finite. No DINOv3 weights are read: the backbone is the Hugging Face
  ``DINOv3ViTModel`` built at random from :data:`VITL16` (the released ViT-L/16's shape), so
  the time and memory are those of the paper's network, not its accuracy;
- ``rasterize``: the rasteriser on the training workload (B*K views, 64 x 64, M = 1016) on
  CUDA against the same call on the CPU (mask agreement, largest point difference) and its
  median time;
- ``ddp``: with 2 or more GPUs, ``python train.py fit`` of a tiny network on a tiny synthetic
  dataset with ``strategy: ddp`` on 2 GPUs (NCCL) at bf16-mixed for 3 steps; the checkpoint
  must reach step 3.

Without CUDA the script prints one line, writes the summary saying so and exits with code 0.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import yaml
from lightning.pytorch.callbacks import Callback

from lightning_canon.command_line import OneLineArgumentParser

REPO = Path(__file__).resolve().parents[1]
SECTIONS = ("bench", "train", "rasterize", "ddp")
PAPER_CONFIG = REPO / "configs" / "paper.yaml"
DEMO_CONFIG = REPO / "configs" / "demo.yaml"

# DINOv3 ViT-L/16 as released (dinov3_vitl16: width 1024, 24 blocks, 16 heads, MLP ratio 4,
# 4 storage tokens, patch 16, RoPE base 100, no key bias), as DINOv3ViTConfig fields.
VITL16: dict[str, Any] = {
    "hidden_size": 1024,
    "num_hidden_layers": 24,
    "num_attention_heads": 16,
    "intermediate_size": 4096,
    "patch_size": 16,
    "num_register_tokens": 4,
    "rope_theta": 100.0,
    "query_bias": True,
    "key_bias": False,
    "value_bias": True,
    "layerscale_value": 1.0,
    "use_gated_mlp": False,
    "hidden_act": "gelu",
}


def paper_module(
    vit_config: dict[str, Any] | None = None,
    net_overrides: dict[str, Any] | None = None,
    n_per_edge: int | None = None,
    backbone_overrides: dict[str, Any] | None = None,
):
    """The paper's ``CanonModule`` (``configs/paper.yaml``) with a random DINOv3 backbone.

    Args:
        vit_config: ``DINOv3ViTConfig`` fields of the backbone (default :data:`VITL16`).
        net_overrides: ``CanonNet`` arguments to replace (tests shrink the network).
        n_per_edge: cube subdivision (default the config's 14); ``num_vertices`` follows.
        backbone_overrides: ``DINOv3Backbone`` arguments to replace (e.g. ``layers``).

    Returns:
        The module, alignment by RANSAC from step 0 (the steady state of a run).
    """
    from benchmarks.bench_step import build_module, load_config
    from lightning_canon.geometry.mesh import cube_mesh

    config = load_config(PAPER_CONFIG)
    model_args = config["model"]["init_args"]
    net = json.loads(json.dumps(model_args["net"]))
    backbone = net["init_args"]["backbone"]["init_args"]
    backbone.update(weights=None, config_overrides=dict(vit_config or VITL16))
    backbone.update(backbone_overrides or {})
    n_per_edge = n_per_edge or model_args["n_per_edge"]
    net["init_args"]["num_vertices"] = int(cube_mesh(n_per_edge).vertices.shape[0])
    net["init_args"].update(net_overrides or {})
    aligner = json.loads(json.dumps(model_args["aligner"]))
    aligner["init_args"]["start_step"] = 0
    return build_module(config, net=net, aligner=aligner, n_per_edge=n_per_edge)


class StepTimer(Callback):
    """Wall time of every training step (CUDA synchronised) and its loss."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.losses: list[float] = []
        self._start = 0.0

    @staticmethod
    def _sync(module) -> None:
        if module.device.type == "cuda":
            torch.cuda.synchronize(module.device)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._sync(pl_module)
        self._start = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._sync(pl_module)
        self.times.append(time.perf_counter() - self._start)
        self.losses.append(float(outputs["loss"]))


class _Batches(torch.utils.data.Dataset):
    """``steps`` training batches cycling through a few synthetic ones (made once, on the CPU)."""

    def __init__(self, steps: int, groups: int, views: int, size: int, distinct: int = 4):
        from benchmarks.bench_gpu import synthetic_batch

        self.steps = steps
        self.batches = [
            synthetic_batch(groups, views, size, "cpu", seed) for seed in range(distinct)
        ]

    def __len__(self) -> int:
        return self.steps

    def __getitem__(self, i: int) -> dict:
        return self.batches[i % len(self.batches)]


def train_run(
    module,
    steps: int = 50,
    groups: int = 8,
    views: int = 4,
    image_size: int = 256,
    accelerator: str = "gpu",
    precision: str = "bf16-mixed",
    warmup: int = 5,
) -> dict[str, Any]:
    """A short ``Trainer.fit`` of ``module`` on synthetic batches; step times and peak memory.

    Args:
        module: a ``CanonModule``.
        steps: optimiser steps.
        groups, views, image_size: the batch (B groups x K views of S px crops).
        accelerator: Lightning accelerator (``"gpu"``; ``"cpu"`` in tests).
        precision: Lightning precision.
        warmup: first steps left out of the median.

    Returns:
        dict: ``step_ms`` (median after ``warmup``), ``step_ms_all``, ``crops_per_s``,
        ``peak_memory_gib`` (CUDA only, else ``None``), ``losses``, ``losses_finite``,
        ``precision``, ``batch`` (B, K, S), ``trainable_parameters``, ``parameters``.
    """
    from lightning.pytorch import Trainer

    timer = StepTimer()
    cuda = accelerator == "gpu"
    trainer = Trainer(
        accelerator=accelerator,
        devices=1,
        precision=precision,
        max_steps=steps,
        max_epochs=1,
        gradient_clip_val=1.0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
        callbacks=[timer],
        default_root_dir=tempfile.mkdtemp(prefix="gpu_check_"),
    )
    loader = torch.utils.data.DataLoader(
        _Batches(steps, groups, views, image_size), batch_size=None, pin_memory=cuda
    )
    if cuda:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    trainer.fit(module, loader)
    times = timer.times[warmup:] or timer.times
    step_s = statistics.median(times)
    return {
        "step_ms": 1e3 * step_s,
        "step_ms_all": [round(1e3 * t, 2) for t in timer.times],
        "crops_per_s": groups * views / step_s,
        "peak_memory_gib": torch.cuda.max_memory_allocated() / 2**30 if cuda else None,
        "losses": timer.losses,
        "losses_finite": all(math.isfinite(x) for x in timer.losses),
        "steps": len(timer.times),
        "precision": precision,
        "batch": [groups, views, image_size],
        "parameters": sum(p.numel() for p in module.parameters()),
        "trainable_parameters": sum(p.numel() for p in module.parameters() if p.requires_grad),
    }


def rasterizer_check(
    device: str = "cuda", batch: int = 32, size: int = 64, n_per_edge: int = 14
) -> dict[str, Any]:
    """The rasteriser on ``device`` against the CPU on the training workload, and its time.

    Returns:
        dict: ``mask_agreement`` (fraction of pixels with the same coverage),
        ``face_agreement`` (same nearest triangle, over pixels covered in both),
        ``max_point_diff`` and ``max_depth_diff`` (over pixels with the same triangle),
        ``median_ms`` and the rest of :func:`benchmarks.bench_rasterize.bench_rasterize`.
    """
    from benchmarks.bench_rasterize import bench_rasterize, cube_cameras
    from lightning_canon.geometry.mesh import cube_mesh
    from lightning_canon.geometry.rasterize import rasterize

    mesh = cube_mesh(n_per_edge)
    K, R, t = cube_cameras(batch, size, torch.Generator().manual_seed(0))
    args = (mesh.vertices.float(), mesh.faces, K.contiguous(), R, t)
    ref = rasterize(*args, size)
    got = rasterize(*(a.to(device) for a in args), size)
    got = type(got)(*(x.cpu() for x in got))
    both = ref.mask & got.mask
    same_face = both & (ref.face_index == got.face_index)
    result = {
        "device": str(device),
        "mask_agreement": float((ref.mask == got.mask).float().mean()),
        "face_agreement": float(same_face.sum() / both.sum().clamp_min(1)),
        "max_point_diff": float((ref.points - got.points).abs()[same_face].max())
        if same_face.any()
        else 0.0,
        "max_depth_diff": float((ref.depth - got.depth).abs()[same_face].max())
        if same_face.any()
        else 0.0,
        "covered_fraction": float(ref.mask.float().mean()),
    }
    result.update(bench_rasterize(batch=batch, size=size, n_per_edge=n_per_edge, device=device))
    return result


# Stacked onto configs/demo.yaml for the DDP smoke run; ddp_overrides fills in the paths.
_DDP_OVERRIDES = """
trainer:
  devices: 2
  strategy: ddp
  precision: bf16-mixed
  max_steps: 3
  log_every_n_steps: 1
  enable_progress_bar: false
  enable_model_summary: false
  logger: [{class_path: lightning.pytorch.loggers.CSVLogger, init_args: {name: ddp}}]
model:
  init_args:
    n_per_edge: 4
    net:
      init_args:
        backbone:
          class_path: lightning_canon.models.ConvBackbone
          init_args: {channels: [8, 16], first_stride: 2}
        num_vertices: 56
        decoder_channels: 16
        mesh_dim: 16
        mesh_depth: 1
        mesh_heads: 2
        mesh_ffn: 32
        embed_dim: 16
        mask_hidden: 8
data:
  init_args:
    groups_per_batch: 2
    views_per_group: 2
    crop_size: 32
    num_workers: 0
    epoch_groups: 4
    max_eval_groups: 2
    synthetic: {sequences: 12, frames_per_sequence: 3, image_size: 48, seed: 0,
                val_fraction: 0.2, workers: 1, progress: false}
"""


def ddp_overrides(root: Path, accelerator: str = "gpu") -> dict[str, Any]:
    """Config stacked onto ``configs/demo.yaml`` for the DDP smoke run: 2 devices, 3 steps,
    a tiny network, a tiny synthetic dataset generated under ``root``."""
    config = yaml.safe_load(_DDP_OVERRIDES)
    data, trainer = root / "data", config["trainer"]
    trainer["accelerator"] = accelerator
    trainer["logger"][0]["init_args"]["save_dir"] = str(root / "runs")
    data_args = config["data"]["init_args"]
    data_args["synthetic"]["out_dir"] = str(data)
    data_args["train_shards"] = data_args["mapping_shards"] = f"{data}/train-*.tar"
    data_args["val_shards"] = f"{data}/val-*.tar"
    data_args["heldout_shards"] = f"{data}/heldout-*.tar"
    return config


def ddp_smoke(root: Path, accelerator: str = "gpu", timeout: int = 900) -> dict[str, Any]:
    """``python train.py fit`` on 2 devices with ``strategy: ddp`` (NCCL on CUDA) for 3 steps.

    Raises:
        RuntimeError: the run failed or its checkpoint did not reach step 3.
    """
    root.mkdir(parents=True, exist_ok=True)
    override = root / "ddp.yaml"
    override.write_text(yaml.safe_dump(ddp_overrides(root, accelerator)))
    env = dict(os.environ, PYTHONWARNINGS="ignore", WANDB_MODE="disabled")
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, str(REPO / "train.py"), "fit", "--config", str(DEMO_CONFIG),
         "--config", str(override)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    seconds = time.perf_counter() - start
    (root / "ddp.log").write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr)[-2000:]
        raise RuntimeError(f"train.py fit (ddp, 2 devices) exited {proc.returncode}:\n{tail}")
    last = root / "runs" / "ddp" / "version_0" / "checkpoints" / "last.ckpt"
    step = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
    if step != 3:
        raise RuntimeError(f"the DDP run's checkpoint is at step {step}, not 3")
    backend = "nccl" if accelerator == "gpu" else "gloo"
    return {"devices": 2, "backend": backend, "global_step": step, "seconds": seconds,
            "log": str(root / "ddp.log")}  # fmt: skip


def _section(summary: dict[str, Any], name: str, fn: Callable[[], Any]) -> None:
    start = time.perf_counter()
    print(f"[gpu_check] {name} ...", flush=True)
    try:
        summary["sections"][name] = {"ok": True, "result": fn()}
    except Exception as error:  # recorded, and the remaining sections still run
        summary["sections"][name] = {
            "ok": False,
            "error": f"{type(error).__name__}: {error}",
            "traceback": traceback.format_exc(),
        }
    summary["sections"][name]["seconds"] = round(time.perf_counter() - start, 1)
    print(f"[gpu_check] {name}: {'ok' if summary['sections'][name]['ok'] else 'FAILED'}",
          flush=True)  # fmt: skip


def _environment() -> dict[str, Any]:
    cuda = torch.cuda.is_available()
    return {
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "python": platform.python_version(),
        "cuda_available": cuda,
        "gpus": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
        if cuda
        else [],
        "bf16_supported": bool(cuda and torch.cuda.is_bf16_supported()),
        "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
    }


def no_cuda_reason() -> str | None:
    """Why CUDA cannot be used here, or ``None`` when it can."""
    if torch.version.cuda is None:
        return f"torch {torch.__version__} is built without CUDA"
    if not torch.cuda.is_available():
        return f"torch {torch.__version__} (CUDA {torch.version.cuda}) sees no CUDA device"
    return None


def format_markdown(summary: dict[str, Any]) -> str:
    """The summary as markdown: environment, then one block per section."""
    env = summary["environment"]
    lines = [
        "# GPU check",
        "",
        f"torch {env['torch']} (CUDA {env['torch_cuda']}), Python {env['python']}; "
        f"GPUs: {', '.join(env['gpus']) or 'none'}; started {env['started']}.",
        "",
    ]
    if summary.get("skipped"):
        return "\n".join(lines + [f"Not run: {summary['skipped']}.", ""])
    lines += ["| section | ok | seconds | figures |", "|---|---|---|---|"]
    for name, s in summary["sections"].items():
        if not s["ok"]:
            figures = s["error"].splitlines()[0][:200]
        else:
            figures = _figures(name, s["result"])
        lines.append(f"| {name} | {'yes' if s['ok'] else 'NO'} | {s['seconds']} | {figures} |")
    return "\n".join(lines + [""])


def _figures(name: str, r: Any) -> str:
    if r is None:
        return "not run"
    if name == "bench":
        return (f"step {r['step_ms']:.0f} ms, peak {r['peak_memory_gib']:.1f} GiB, rasterize "
                f"{r['rasterize']['median_ms']:.2f} ms, inference "
                f"{r['inference']['images_per_s']:.0f} images/s")  # fmt: skip
    if name == "train":
        mem = "" if r["peak_memory_gib"] is None else f", peak {r['peak_memory_gib']:.1f} GiB"
        return (f"{r['precision']}, batch {r['batch'][0]}x{r['batch'][1]} at {r['batch'][2]} px: "
                f"median step {r['step_ms']:.0f} ms ({r['crops_per_s']:.0f} crops/s){mem}, "
                f"losses finite: {r['losses_finite']}")  # fmt: skip
    if name == "rasterize":
        return (f"mask agreement {r['mask_agreement']:.5f}, same triangle "
                f"{r['face_agreement']:.5f}, max point diff {r['max_point_diff']:.1e}, "
                f"{r['median_ms']:.2f} ms")  # fmt: skip
    if name == "ddp":
        return f"{r['devices']} devices, {r['backend']}, step {r['global_step']}"
    return str(r)[:200]


def write_summary(summary: dict[str, Any], out: Path) -> None:
    """``gpu_check.json`` and ``gpu_check.md`` in ``out``."""
    (out / "gpu_check.json").write_text(json.dumps(summary, indent=2, default=str))
    (out / "gpu_check.md").write_text(format_markdown(summary))


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit code (0 also when no CUDA is present)."""
    parser = OneLineArgumentParser(
        prog="python -m benchmarks.gpu_check", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--out", required=True, help="folder for gpu_check.json and .md")
    parser.add_argument("--steps", type=int, default=50, help="training steps of the train run")
    parser.add_argument("--groups", type=int, default=8, help="sequence groups per batch")
    parser.add_argument("--views", type=int, default=4, help="views per group")
    parser.add_argument("--skip", nargs="*", default=[], choices=SECTIONS, help="sections to skip")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.groups < 1 or args.views < 1:
        print("gpu_check: --steps, --groups and --views must be positive", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        marker = out / ".gpu_check_write_test"
        marker.write_text("")
        marker.unlink()
    except OSError as error:
        print(f"gpu_check: cannot write to --out {out}: {error.strerror or error}", file=sys.stderr)
        return 2
    summary: dict[str, Any] = {"environment": _environment(), "sections": {}}
    reason = no_cuda_reason()
    if reason is not None:
        summary["skipped"] = f"no CUDA ({reason})"
        write_summary(summary, out)
        print(f"gpu_check: no CUDA: {reason}; nothing was run (summary in {out})")
        return 0

    if "bench" not in args.skip:
        from benchmarks.bench_gpu import bench_gpu

        _section(summary, "bench", lambda: bench_gpu(vit="l"))
        write_summary(summary, out)
    if "train" not in args.skip:
        torch.manual_seed(0)
        _section(summary, "train", lambda: train_run(paper_module(), args.steps, args.groups,
                                                      args.views, 256))  # fmt: skip
        write_summary(summary, out)
    if "rasterize" not in args.skip:
        views = args.groups * args.views
        _section(summary, "rasterize", lambda: rasterizer_check("cuda", batch=views))
        write_summary(summary, out)
    if "ddp" not in args.skip:
        if torch.cuda.device_count() >= 2:
            _section(summary, "ddp", lambda: ddp_smoke(out / "ddp"))
        else:
            summary["sections"]["ddp"] = {"ok": True, "result": None, "seconds": 0.0,
                                          "note": "one GPU: DDP not run"}  # fmt: skip
    summary["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    write_summary(summary, out)
    failed = [name for name, s in summary["sections"].items() if not s["ok"]]
    print(format_markdown(summary))
    if failed:
        print(f"gpu_check: FAILED: {', '.join(failed)} (details in {out / 'gpu_check.json'})")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
