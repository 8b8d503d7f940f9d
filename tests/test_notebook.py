"""``notebooks/inference.ipynb`` runs top to bottom on a tiny checkpoint (so it cannot rot)."""

from __future__ import annotations

import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

sys.path.insert(0, str(Path(__file__).resolve().parent))
import inference_helpers  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "inference.ipynb"


def test_inference_notebook_executes(tmp_path, monkeypatch):
    ckpt = inference_helpers.make_checkpoint(tmp_path / "run", mask_bias=20.0)
    data = inference_helpers.make_shards(tmp_path / "data", sequences=8, frames=2, size=48)
    monkeypatch.setenv("LIGHTNING_CANON_CKPT", str(ckpt))
    monkeypatch.setenv("LIGHTNING_CANON_DATA", str(data))
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend shows figures
    monkeypatch.setenv("PYTHONWARNINGS", "ignore")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(
        nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(REPO)}}
    )
    try:
        client.execute()
    except Exception as exn:  # show the failing cell's error, not nbclient's wrapper only
        pytest.fail(f"notebook failed: {exn}")
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 2  # axes overlays and correspondence maps
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    assert "exit code" in text
