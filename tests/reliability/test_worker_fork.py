"""Dataloader workers fork from a parent whose OpenCV thread pool is running.

``cv2.setNumThreads`` called inside a forked worker waits on pool threads that the fork did not
copy and hangs (intermittently: about two forks in three on a 2-core machine). The parent sets
OpenCV's thread count before the workers start; this test forks workers repeatedly after warming
the parent's pool and fails on a hang instead of hanging the suite.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import inference_helpers

SCRIPT = textwrap.dedent(
    """
    import sys
    import cv2
    import numpy as np
    from lightning_canon.data.datamodule import SequenceGroupDataModule

    image = np.random.default_rng(0).integers(0, 255, (1500, 1500, 3), dtype=np.uint8)
    dm = SequenceGroupDataModule(train_shards=sys.argv[1] + "/train-*.tar", num_workers=2)
    for _ in range(6):
        cv2.setNumThreads(4)  # the parent's pool runs again before every fork
        cv2.GaussianBlur(image, (9, 9), 0)
        batches = list(dm.eval_dataloader(sys.argv[1] + "/val-*.tar"))
        assert batches, "no batch"
    print("ok")
    """
)


def test_workers_fork_safely_from_a_parent_with_opencv_threads(tmp_path: Path) -> None:
    data = inference_helpers.make_shards(tmp_path / "data")
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(data)],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-2000:]
