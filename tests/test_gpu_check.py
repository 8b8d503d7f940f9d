"""``python -m benchmarks.gpu_check`` on the CPU: the no-CUDA exit, and its sections' code paths.

The sections themselves need CUDA; here each runs on the CPU at tiny sizes (the training run
at bf16-mixed through a real Trainer with a random DINOv3 backbone, the rasteriser check
against itself, the DDP smoke run with gloo), so that the GPU run is not their first run.
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from benchmarks import gpu_check

TINY_VIT = {**gpu_check.VITL16, "hidden_size": 64, "num_hidden_layers": 2,
            "num_attention_heads": 4, "intermediate_size": 128}  # fmt: skip
TINY_NET = {"decoder_channels": 16, "pool_scales": [1, 2], "mesh_dim": 16, "mesh_depth": 1,
            "mesh_heads": 2, "mesh_ffn": 32, "embed_dim": 16, "mask_hidden": 8}  # fmt: skip

needs_no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA exit")


@needs_no_cuda
def test_without_cuda_one_line_exit_0_and_a_summary(tmp_path, capsys):
    out = tmp_path / "gpu"
    assert gpu_check.main(["--out", str(out)]) == 0
    printed = capsys.readouterr()
    assert printed.out.startswith("gpu_check: no CUDA: ") and printed.out.count("\n") == 1
    assert "nothing was run" in printed.out and "Traceback" not in printed.err
    summary = json.loads((out / "gpu_check.json").read_text())
    assert summary["skipped"].startswith("no CUDA (")
    assert summary["sections"] == {} and summary["environment"]["cuda_available"] is False
    assert "Not run: no CUDA" in (out / "gpu_check.md").read_text()


def test_user_mistakes_exit_2_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert gpu_check.main(["--out", str(blocker / "sub")]) == 2
    assert capsys.readouterr().err.startswith("gpu_check: cannot write to --out")
    assert gpu_check.main(["--out", str(tmp_path / "x"), "--steps", "0"]) == 2


def test_vitl16_config_has_the_released_models_size():
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    with torch.device("meta"):
        vit = DINOv3ViTModel(DINOv3ViTConfig(**gpu_check.VITL16))
    params = sum(p.numel() for p in vit.parameters())
    assert 0.29e9 < params < 0.31e9  # DINOv3 ViT-L/16: 0.3 B parameters
    assert vit.config.num_hidden_layers == 24 and vit.config.hidden_size == 1024


def test_train_run_bf16_on_cpu_with_a_random_dinov3_backbone():
    from lightning_canon.models import DINOv3Backbone

    torch.manual_seed(0)
    module = gpu_check.paper_module(TINY_VIT, TINY_NET, n_per_edge=3,
                                    backbone_overrides={"layers": [0, 1, 1, 1]})  # fmt: skip
    assert isinstance(module.net.backbone, DINOv3Backbone)
    assert module.num_vertices == 26 and module.aligner.start_step == 0
    result = gpu_check.train_run(module, steps=3, groups=2, views=2, image_size=64,
                                 accelerator="cpu", warmup=1)  # fmt: skip
    assert result["steps"] == 3 and result["losses_finite"] and len(result["losses"]) == 3
    assert result["step_ms"] > 0 and result["peak_memory_gib"] is None
    # The paper's backbone is frozen but for LoRA.
    lora = sum(p.numel() for n, p in module.named_parameters() if "lora" in n)
    frozen = sum(p.numel() for p in module.net.backbone.parameters() if not p.requires_grad)
    assert lora > 0 and frozen > 0
    assert 0 < result["trainable_parameters"] < result["parameters"]
    assert "median step" in gpu_check._figures("train", result)


def test_rasterizer_check_runs_and_agrees_with_itself():
    result = gpu_check.rasterizer_check("cpu", batch=2, size=16, n_per_edge=3)
    assert result["mask_agreement"] == 1.0 and result["face_agreement"] == 1.0
    assert result["max_point_diff"] == 0.0 and 0 < result["covered_fraction"] < 1
    assert math.isfinite(result["median_ms"])
    assert "mask agreement" in gpu_check._figures("rasterize", result)


def test_a_failing_section_is_recorded_and_formatted():
    summary = {"environment": gpu_check._environment(), "sections": {}}

    def boom():
        raise RuntimeError("out of memory\nmore")

    gpu_check._section(summary, "train", boom)
    gpu_check._section(summary, "ddp", lambda: None)
    assert summary["sections"]["train"]["ok"] is False
    assert "RuntimeError: out of memory" in summary["sections"]["train"]["error"]
    table = gpu_check.format_markdown(summary)
    assert "| train | NO |" in table and "| ddp | yes |" in table


@pytest.mark.slow
def test_ddp_smoke_with_gloo_on_two_cpu_processes(tmp_path):
    result = gpu_check.ddp_smoke(tmp_path, accelerator="cpu", timeout=600)
    assert result["global_step"] == 3 and result["backend"] == "gloo"
