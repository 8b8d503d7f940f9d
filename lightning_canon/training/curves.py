"""Learning curves of a run from its CSV log: ``python -m lightning_canon.training.curves RUN_DIR``.

Reads ``RUN_DIR/metrics.csv`` (written by Lightning's CSVLogger) and draws the training loss
terms, the alignment statistics and the validation pose accuracy against the step, so a run can
be judged by the numbers that matter (held-out pose accuracy), not by its training loss alone.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from lightning_canon.command_line import OneLineArgumentParser

PANELS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("training loss", ("train/corr_ce", "train/mask_loss")),
    ("alignment", ("train/inlier_ratio", "train/align_cos", "train/label_acc")),
    ("held-out pose (symmetry-aware)", ("val/acc30", "val/acc15", "val/mapping_acc30")),
    ("emergence: training sequences sharing a frame", ("val/frame_agree30",)),
)


def read_metrics(path: str | Path) -> dict[str, list[tuple[int, float]]]:
    """``metrics.csv`` -> {metric: [(step, value), ...]} with empty cells skipped."""
    series: dict[str, list[tuple[int, float]]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            step = int(float(row["step"]))
            for key, value in row.items():
                if key in ("step", "epoch") or value in ("", None):
                    continue
                v = float(value)
                if math.isfinite(v):
                    series.setdefault(key, []).append((step, v))
    return series


def plot_curves(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Draw the panels of :data:`PANELS` for ``run_dir``; returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    metrics = run_dir / "metrics.csv"
    if not metrics.is_file():
        raise FileNotFoundError(f"no metrics.csv in {run_dir} (is it a CSVLogger run folder?)")
    series = read_metrics(metrics)
    out = Path(out) if out is not None else run_dir / "curves.png"
    fig, axes = plt.subplots(1, len(PANELS), figsize=(5 * len(PANELS), 3.6))
    for ax, (title, keys) in zip(axes, PANELS, strict=True):
        for key in keys:
            if key in series:
                steps, values = zip(*series[key], strict=True)
                ax.plot(steps, values, marker="o" if key.startswith("val/") else None, label=key)
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", help="a CSVLogger run folder, e.g. runs/demo/version_0")
    parser.add_argument("--out", default=None, help="PNG path (default: RUN_DIR/curves.png)")
    args = parser.parse_args(argv)
    try:
        print(plot_curves(args.run_dir, args.out))
    except FileNotFoundError as err:
        raise SystemExit(f"error: {err}") from None


if __name__ == "__main__":
    main()
