"""A checkpoint of a run trained with ``compile_network`` is rebuilt eagerly for inference."""

from __future__ import annotations

import inference_helpers
import torch

from lightning_canon.checkpoint import load_checkpoint


def test_predict_rebuilds_a_compiled_run_without_compiling(tmp_path):
    path = inference_helpers.make_checkpoint(tmp_path / "run")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    ckpt["hyper_parameters"]["compile_network"] = {"backend": "eager"}
    torch.save(ckpt, path)
    loaded = load_checkpoint(path)
    assert loaded.hyper_parameters["compile_network"] == {"backend": "eager"}
    assert loaded.module.net._compiled_call_impl is None
