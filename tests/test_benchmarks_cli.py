"""Smoke test of ``python -m benchmarks``: every benchmark at tiny sizes, so none can rot."""

from __future__ import annotations

import json

import pytest
import torch

from benchmarks.__main__ import format_table, main, run_all


@pytest.fixture(scope="module")
def tiny_shards(tmp_path_factory) -> str:
    from lightning_canon.data.synthetic import generate_dataset

    out = tmp_path_factory.mktemp("shards")
    generate_dataset(out, sequences=6, frames_per_sequence=4, image_size=64, seed=0,
                     workers=1, progress=False, val_fraction=0.0)  # fmt: skip
    return f"{out}/train-*.tar"


def test_run_all_tiny(tiny_shards, tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        results = run_all(
            out_dir=tmp_path,
            gpu=False,
            profile="tiny",
            data_overrides={
                "train_shards": tiny_shards,
                "groups_per_batch": 2,
                "views_per_group": 2,
                "num_workers": 0,
                "shuffle_buffer": 4,
            },
        )
    finally:
        torch.set_num_threads(threads)
    step = results["step"]
    assert set(step["ms"]) == {
        "network", "alignment", "rasterize", "labels_loss", "optimizer", "data_wait"
    }  # fmt: skip
    assert abs(sum(step["share"].values()) - 1.0) < 1e-6
    assert step["network_flops"] > 0
    # the demo trains at bf16-mixed: the step and the matmul peak are measured at bf16 too
    assert step["precision"] == "bf16-mixed" and results["matmul"]["dtype"] == "bfloat16"
    for name in ("overhead_share", "network_vs_matmul", "ransac_speedup", "loader_vs_consumption"):
        assert results["ratios"][name]["value"] > 0
    assert [r["num_vertices"] for r in results["mesh_sweep"]] == [26, 56]
    assert (tmp_path / "mesh_sweep.png").stat().st_size > 0
    table = format_table(results)
    assert "| network |" in table and "RANSAC" in table
    json.dumps(results, default=str)


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    assert "--quick" in capsys.readouterr().out


def test_paper_step_runs_tiny():
    from benchmarks.bench_paper_step import bench_paper_step

    r = bench_paper_step(vit="s", groups=1, views=2, image_size=64, n_per_edge=4, threads=1)
    assert r["images"] == 2 and r["wall_s"] > 0 and r["paper_batch_wall_s"] > r["wall_s"]


def test_the_step_runs_at_the_configs_precision():
    import torch

    from benchmarks.bench_step import autocast_of

    layer = torch.nn.Linear(4, 4)
    x = torch.rand(2, 4)
    for precision, dtype in (("bf16-mixed", torch.bfloat16), ("32-true", torch.float32)):
        with autocast_of({"trainer": {"precision": precision}})():
            assert layer(x).dtype == dtype
    with autocast_of(None)():
        assert layer(x).dtype == torch.float32
