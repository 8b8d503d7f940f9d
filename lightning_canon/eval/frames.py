"""The emerging frame as a picture: modes of the aligned frames per category, and their axes.

Each training sequence is aligned from its views as in training, and its aligned frame is the
rotation ``R_cube_obj`` between that cube frame and the sequence's true object frame
(``CanonModule.validation_step``, the frames that ``val/frame_agree30`` scores):
``x_cube = R_cube_obj @ x_obj``. Column j of ``R_cube_obj`` is where the object's axis j lands
in the cube frame; the picture draws those three directions per sequence. Sequences that share
one frame put their x (red), y (green) and z (blue) axes on three tight spots of the sphere.

For a symmetric class (``lightning_canon.eval.metrics``) the object-side turns about the object's
up axis y are free, so only the y axis is determined; x and z may lie anywhere on the circle
perpendicular to it, and the modes are counted with the symmetry-aware distance.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor

from lightning_canon.eval.metrics import frame_agreement, symmetric_rotation_error_deg

_SYMMETRY_TEXT = {
    0: "sym 0: x, z free about y",
    1: "sym 1",
    2: "sym 2: half turns about y free",
    4: "sym 4: quarter turns about y free",
}
_AXIS_COLOURS = ("red", "green", "blue")


class FrameModes(NamedTuple):
    """Greedy modes of one category's aligned frames.

    Attributes:
        sizes: members per mode, largest first (they sum to the category's sequences).
        labels: (n,) mode index of each sequence, in the category's sequence order.
    """

    sizes: list[int]
    labels: Tensor


def frame_modes(frames: Tensor, symmetry: Tensor | int, threshold_deg: float = 30.0) -> FrameModes:
    """Greedy clustering of one category's frames within ``threshold_deg``.

    With ``d`` the symmetry-aware geodesic distance of
    :func:`~lightning_canon.eval.metrics.symmetric_rotation_error_deg` (the one
    :func:`~lightning_canon.eval.metrics.frame_agreement` uses), the frame with the most
    unassigned frames within ``threshold_deg`` becomes a mode centre and takes them all; this
    repeats until every frame is assigned. Ties go to the lower index.

    Args:
        frames: (n, 3, 3) rotations ``R_cube_obj``.
        symmetry: symmetry class (int, or (n,) classes; the first is used for the category).
        threshold_deg: mode radius.

    Returns:
        :class:`FrameModes`.

    Example:
        >>> from lightning_canon.geometry.rotations import rotation_y
        >>> F = torch.stack([torch.eye(3), rotation_y(torch.tensor(math.pi))])
        >>> frame_modes(F, 1).sizes, frame_modes(F, 2).sizes
        ([1, 1], [2])
    """
    if frames.ndim != 3 or frames.shape[1:] != (3, 3):
        raise ValueError(f"frames must be (n, 3, 3), got {tuple(frames.shape)}")
    n = frames.shape[0]
    sym = int(torch.as_tensor(symmetry).reshape(-1)[0]) if n else 1
    F = frames.double()
    close = (
        symmetric_rotation_error_deg(
            F[:, None].expand(n, n, 3, 3), F[None].expand(n, n, 3, 3), sym
        )  # (n, n)
        <= threshold_deg
    )
    labels = torch.full((n,), -1, dtype=torch.long)
    sizes: list[int] = []
    while bool((labels < 0).any()):
        free = labels < 0
        counts = (close & free[None, :] & free[:, None]).sum(dim=1)  # (n,)
        centre = int(counts.argmax())
        members = close[centre] & free
        labels[members] = len(sizes)
        sizes.append(int(members.sum()))
    return FrameModes(sizes, labels)


def category_frames(
    frames: Tensor,
    categories: Sequence[str],
    symmetry: Tensor | Sequence[int],
    threshold_deg: float = 30.0,
    heldout: Collection[str] = (),
) -> dict[str, dict[str, Any]]:
    """Per category: its symmetry class, sequences, modes and frame agreement.

    Args:
        frames: (N, 3, 3) aligned frames ``R_cube_obj``, one per sequence.
        categories: N category names.
        symmetry: (N,) symmetry classes.
        threshold_deg: mode radius and agreement threshold.
        heldout: the categories the network was not trained on.

    Returns:
        dict: ``<category>`` -> ``symmetry`` (int), ``sequences`` (int), ``num_modes`` (int),
        ``mode_sizes`` (list, largest first), ``agreement`` (float, or None with one sequence:
        :func:`~lightning_canon.eval.metrics.frame_agreement`), ``heldout`` (bool).
    """
    sym = torch.as_tensor(symmetry, dtype=torch.long).reshape(-1)
    if frames.ndim != 3 or frames.shape[1:] != (3, 3):
        raise ValueError(f"frames must be (N, 3, 3), got {tuple(frames.shape)}")
    if frames.shape[0] != len(categories) or sym.shape[0] != len(categories):
        raise ValueError(
            f"{frames.shape[0]} frames, {len(categories)} categories, {sym.shape[0]} symmetries"
        )
    agreement = frame_agreement(frames, categories, sym, threshold_deg)
    out: dict[str, dict[str, Any]] = {}
    for cat in sorted(set(categories)):
        idx = [i for i, c in enumerate(categories) if c == cat]
        modes = frame_modes(frames[idx], sym[idx], threshold_deg)
        out[cat] = {
            "symmetry": int(sym[idx[0]]),
            "sequences": len(idx),
            "num_modes": len(modes.sizes),
            "mode_sizes": modes.sizes,
            "agreement": agreement.get(cat),
            "heldout": cat in heldout,
        }
    return out


def mean_agreement(summary: dict[str, dict[str, Any]]) -> dict[str, float | None]:
    """Frame agreement averaged over the training and over the held-out categories of a
    :func:`category_frames` summary (categories without an agreement left out; None when a
    group has none)."""
    groups: dict[str, list[float]] = {"training": [], "heldout": []}
    for rec in summary.values():
        if rec["agreement"] is not None:
            groups["heldout" if rec.get("heldout") else "training"].append(rec["agreement"])
    return {name: (sum(v) / len(v) if v else None) for name, v in groups.items()}


def sphere_coordinates(directions: Tensor) -> tuple[Tensor, Tensor]:
    """Unit cube-frame directions -> (longitude, latitude) in radians for a map of the sphere.

    The cube's y axis (up, the symmetry axis) is the pole: ``lat = asin(d_y)``,
    ``lon = atan2(d_x, d_z)``, so +z is at the centre of the map and +x to its right.

    Args:
        directions: (..., 3) directions (normalised here).

    Returns:
        ``(lon, lat)``, each (...), lon in [-pi, pi], lat in [-pi/2, pi/2].
    """
    d = directions / directions.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.atan2(d[..., 0], d[..., 2]), torch.asin(d[..., 1].clamp(-1.0, 1.0))


def plot_frames(
    path: str | Path,
    frames: Tensor,
    categories: Sequence[str],
    symmetry: Tensor | Sequence[int],
    summary: dict[str, dict[str, Any]] | None = None,
    title: str | None = None,
) -> Path:
    """Write a PNG with one Mollweide (equal-area) map of the sphere per category.

    Each sequence contributes three points: the columns of its ``R_cube_obj``, i.e. its object
    x (red), y (green) and z (blue) axes in the cube frame, placed by
    :func:`sphere_coordinates`. The panel title gives the category, its symmetry class (with
    the axes left free by it), the number of modes and the frame agreement; the panels of
    held-out categories (``heldout`` in ``summary``) come last, say so and have a grey
    background.

    Args:
        path: output PNG.
        frames: (N, 3, 3) aligned frames ``R_cube_obj``.
        categories: N category names.
        symmetry: (N,) symmetry classes.
        summary: :func:`category_frames` of the same frames (computed when None).
        title: figure title.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = summary if summary is not None else category_frames(frames, categories, symmetry)
    names = sorted(summary, key=lambda c: (bool(summary[c].get("heldout")), c))
    cols = min(4, max(1, len(names)))
    rows = math.ceil(len(names) / cols)
    fig = plt.figure(figsize=(4.2 * cols, 2.6 * rows + 0.6))
    lon, lat = sphere_coordinates(frames.double().transpose(-1, -2))  # (N, 3): axis j per row
    for k, cat in enumerate(names):
        ax = fig.add_subplot(rows, cols, k + 1, projection="mollweide")
        idx = [i for i, c in enumerate(categories) if c == cat]
        for j, colour in enumerate(_AXIS_COLOURS):
            ax.scatter(lon[idx, j], lat[idx, j], s=9, c=colour, alpha=0.6, linewidths=0)
        ax.set_xticklabels([])
        ax.set_yticklabels([])
        ax.grid(True, alpha=0.3)
        rec = summary[cat]
        agree = "n/a" if rec["agreement"] is None else f"{rec['agreement']:.2f}"
        sym_text = _SYMMETRY_TEXT.get(rec["symmetry"], f"sym {rec['symmetry']}")
        held = ", held out" if rec.get("heldout") else ""
        if held:
            ax.set_facecolor("0.9")
        ax.set_title(
            f"{cat} ({sym_text}{held})\n{rec['num_modes']} mode(s) of {rec['sequences']}, "
            f"agree30 {agree}",
            fontsize=9,
        )
    fig.suptitle(
        (title + "\n" if title else "")
        + "object axes in the cube frame: x red, y green, z blue (pole: cube y; centre: cube z)",
        fontsize=10,
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------ from a checkpoint
def collect_frames(
    checkpoint: Any, shards: Sequence[str], batch_size: int = 8, limit: int | None = None
) -> dict[str, Any]:
    """Align every sequence of ``shards`` as validation does and keep its aligned frame.

    The loader is the validation mapping loader (``SequenceGroupDataModule.eval_dataloader``:
    every view, ground truth, SfM cameras); each batch goes through
    :meth:`~lightning_canon.training.module.CanonModule.validation_step`, whose ``frame`` is
    the per-sequence ``R_cube_obj``.

    Args:
        checkpoint: a :class:`~lightning_canon.checkpoint.LoadedCheckpoint`.
        shards: training shards with ground truth and SfM cameras.
        batch_size: groups per batch.
        limit: at most this many sequences.

    Returns:
        dict: ``frame`` (N, 3, 3), ``category`` (N names), ``symmetry`` (N,) int64.
    """
    from lightning.fabric.utilities.apply_func import move_data_to_device

    from lightning_canon.command_line import InputError
    from lightning_canon.data import schema

    dm = checkpoint.eval_datamodule(shards, batch_size, limit)
    module = checkpoint.module
    loader = dm.eval_dataloader(",".join(shards), with_ground_truth=True, views="all")
    frames: list[Tensor] = []
    categories: list[str] = []
    symmetry: list[Tensor] = []
    with torch.no_grad():
        for i, batch in enumerate(loader):
            batch = move_data_to_device(batch, module.device)
            out = module.validation_step(batch, i)
            if "frame" not in out:
                continue
            frames.append(out["frame"].double())
            categories.extend(str(c) for c in batch[schema.BATCH_CATEGORY])
            sym = torch.as_tensor(batch[schema.BATCH_SYMMETRY]).reshape(-1).long().cpu()
            symmetry.append(sym)
    if not frames:
        raise InputError(
            f"no sequence of {len(shards)} shard(s) had several views with ground truth and "
            f"SfM cameras ({dm.skipped} skipped; first shard: {shards[0]})"
        )
    return {"frame": torch.cat(frames), "category": categories, "symmetry": torch.cat(symmetry)}


def frames_report(
    ckpt: str | Path,
    data: str,
    out: str | Path,
    limit: int | None = None,
    batch_size: int = 8,
    device: str = "cpu",
    trust_checkpoint: bool = False,
    threshold_deg: float = 30.0,
    heldout: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Align the training sequences of ``data`` with ``ckpt``, draw them, count their modes.

    Writes ``out`` (the PNG of :func:`plot_frames`) and ``out`` with suffix ``.json`` (the
    report returned). The held-out categories are ``heldout`` when given, else those of
    ``data`` outside the checkpoint's ``train_categories`` (none when the run trained on every
    category of its shards).

    Args:
        ckpt: checkpoint path.
        data: training shards with ground truth (folder, glob or comma list).
        out: output PNG path.
        limit: at most this many sequences.
        batch_size: groups per batch.
        device: torch device.
        trust_checkpoint: allow checkpoints that need full unpickling.
        threshold_deg: mode radius and agreement threshold.
        heldout: the categories the network was not trained on.

    Returns:
        dict: ``checkpoint``, ``global_step``, ``shards``, ``sequences``, ``threshold_deg``,
        ``heldout`` (sorted names), ``mean_agreement`` (:func:`mean_agreement`),
        ``per_category`` (:func:`category_frames`), ``files``.
    """
    from lightning_canon.checkpoint import load_checkpoint
    from lightning_canon.command_line import InputError, check_device
    from lightning_canon.eval.evaluation import check_shards_safe, resolve_shards

    if limit is not None and limit < 1:
        raise InputError(f"--limit must be >= 1, got {limit}")
    if batch_size < 1:
        raise InputError(f"--batch-size must be >= 1, got {batch_size}")
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise InputError(f"--out must name a .png file, got {str(out)!r}")
    check_device(device)
    shards = resolve_shards(data, "mapping")
    check_shards_safe(shards, "--data")
    checkpoint = load_checkpoint(ckpt, trust_checkpoint, device)
    got = collect_frames(checkpoint, shards, batch_size, limit)
    if heldout is None:
        trained = checkpoint.train_categories
        heldout = [] if trained is None else sorted(set(got["category"]) - set(trained))
    elif unknown := sorted(set(heldout) - set(got["category"])):
        raise InputError(
            f"--heldout names {', '.join(unknown)}, which the sequences read from --data do "
            f"not hold (their categories: {', '.join(sorted(set(got['category'])))})"
        )
    summary = category_frames(
        got["frame"], got["category"], got["symmetry"], threshold_deg, set(heldout)
    )
    title = f"{Path(ckpt).name}, step {checkpoint.global_step}: {len(got['category'])} sequences"
    plot_frames(out, got["frame"], got["category"], got["symmetry"], summary, title)
    report = {
        "checkpoint": str(ckpt),
        "global_step": int(checkpoint.global_step),
        "shards": list(shards),
        "sequences": len(got["category"]),
        "threshold_deg": threshold_deg,
        "heldout": sorted(heldout),
        "mean_agreement": mean_agreement(summary),
        "per_category": summary,
        "files": {"png": str(out), "json": str(out.with_suffix(".json"))},
    }
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def print_report(report: dict[str, Any], file: Any = None) -> None:
    """One line per category: symmetry class, sequences, mode sizes and agreement (``file``:
    stdout when None)."""
    file = sys.stdout if file is None else file
    print(f"{report['sequences']} sequences, step {report['global_step']}", file=file)
    for cat, rec in report["per_category"].items():
        agree = "n/a" if rec["agreement"] is None else f"{rec['agreement']:.3f}"
        held = " (held out)" if rec.get("heldout") else ""
        print(
            f"  {cat}{held}: sym {rec['symmetry']}, {rec['sequences']} sequences, "
            f"{rec['num_modes']} mode(s) {rec['mode_sizes']}, agree30 {agree}",
            file=file,
        )
    means = report.get("mean_agreement", {})
    for group in ("training", "heldout"):
        if means.get(group) is not None:
            name = "held-out" if group == "heldout" else group
            print(f"  mean agree30 over the {name} categories: {means[group]:.3f}", file=file)
    print(f"  wrote {report['files']['png']} and {report['files']['json']}", file=file)
