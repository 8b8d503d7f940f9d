"""``python -m benchmarks.bench_compile`` at tiny sizes (dynamo's ``eager`` backend: no code
generation), so that the script cannot rot; the inductor figures are in docs/performance.md.

Slow: tracing the demo network takes about 15 s of CPU even without code generation."""

from __future__ import annotations

import pytest
import torch

from benchmarks.bench_compile import bench_compile


@pytest.mark.slow
def test_bench_compile_tiny():
    torch._dynamo.reset()
    r = bench_compile(repeats=2, warmup=0, groups=1, views=2, crop_size=32,
                      compile_args={"backend": "eager"})  # fmt: skip
    assert r["images"] == [2, 3, 32, 32] and r["repeats"] == 2
    assert r["eager_ms"] > 0 and r["compiled_ms"] > 0 and r["compile_s"] > 0
    assert r["speedup"] == r["eager_ms"] / r["compiled_ms"]
    assert r["max_abs_diff"] <= 1e-5 * max(1.0, r["max_abs_output"])
