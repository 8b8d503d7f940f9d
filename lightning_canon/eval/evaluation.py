"""Single-view evaluation of a checkpoint with the paper's protocol (the library behind
``python -m lightning_canon.evaluate``; protocols, data arguments and output files:
docs/inference.md).

Every view of every evaluation sample is a single-image query: the crop (mask box plus the
training crop padding, resized to the network's crop size, K updated) goes through
:meth:`~lightning_canon.training.module.CanonModule.predict_pose` and the predicted
``R_cam_cube`` is compared with the ground truth ``R_cam_obj`` (docs/design.md section 10).
The learned frame differs from a dataset's object frame by a fixed rotation per category,
``R_gt ~ R_pred @ B_c``; the scoring is :mod:`lightning_canon.eval.protocol`, the one that
validation during training logs: ``mapped`` (``B_c`` fitted on ``--mapping-from``, the
headline), ``unmapped`` (``B = I``) and ``oracle`` (the best of the 24 cube rotations chosen ON
THE TEST SET: an upper bound, always labelled ORACLE), each with the ``raw`` and the
``symmetric`` error. A failed PnP counts as a 180 degree error.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import sys
import tarfile
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lightning_canon.checkpoint import LoadedCheckpoint, check_crop_size, load_checkpoint
from lightning_canon.command_line import (
    InputError,
    check_device,
    check_output_folder,
)

__all__ = [
    "check_shards_safe",
    "collect_predictions",
    "evaluate",
    "kinds_text",
    "resolve_shards",
]

ORACLE_NOTE = (
    "ORACLE: per category the best of the 24 cube rotations, chosen on the evaluation set "
    "itself; an upper bound, not a transfer result. Report it separately."
)
NO_MAPPING_WARNING = (
    "WARNING: no --mapping-from: the learned frame is NOT mapped to this dataset's convention. "
    "Only 'unmapped' (raw predictions, B = I) and ORACLE numbers (best of 24 cube rotations "
    "chosen ON THE TEST SET, an upper bound) are reported. Pass --mapping-from with training "
    "sequences that have ground truth for the headline 'mapped' numbers."
)
EVAL_SPLITS = ("test", "heldout", "val")


# ------------------------------------------------------------------------------------ shards
def resolve_shards(spec: str, role: str = "data", split: str | None = None) -> list[str]:
    """Shard files for ``--data`` (``role="data"``) or ``--mapping-from`` (``"mapping"``).

    Args:
        spec: folder, glob, brace pattern or comma list.
        role: ``"data"`` prefers test, heldout, val shards in a folder; ``"mapping"`` prefers
            train shards.
        split: for a folder, read exactly ``<split>-*.tar``.

    Returns:
        Sorted existing shard paths.

    Raises:
        InputError: nothing matches.
    """
    from lightning_canon.data.pipeline import expand_shards

    flag = "--data" if role == "data" else "--mapping-from"
    path = Path(spec).expanduser()
    if path.is_dir():
        order = [split] if split else (list(EVAL_SPLITS) if role == "data" else ["train"])
        for name in order:
            found = sorted(str(p) for p in path.glob(f"{name}-*.tar"))
            if found:
                return found
        if split:
            raise InputError(f"{flag} {spec}: no {split}-*.tar shards in this folder")
        found = sorted(str(p) for p in path.glob("*.tar"))
        if not found:
            raise InputError(f"{flag} {spec}: the folder holds no .tar shards")
        return found
    try:
        return expand_shards(spec, check_manifest=False)  # evaluate() checks and reports
    except FileNotFoundError as exn:
        raise InputError(f"{flag}: {exn}") from None


def check_shards_safe(shards: Sequence[str], flag: str = "--data") -> None:
    """Raise :class:`InputError` if a shard has a member that decoding would refuse.

    Reads the tar headers only (no member data): a pickle or unknown member type (see
    :func:`lightning_canon.data.schema.check_member_safe`) stops the run before the model is
    loaded. Unreadable shards are left to the reader, which skips their bad samples.
    """
    from lightning_canon.data import schema

    for shard in shards:
        try:
            with tarfile.open(shard) as tar:
                for member in tar:
                    # webdataset's grouping: key up to the first dot of the base name.
                    suffix = member.name.rsplit("/", 1)[-1].partition(".")[2]
                    if member.isfile() and suffix:
                        schema.check_member_safe(suffix)
        except schema.UnsafeShardError as exn:
            raise InputError(f"{flag} {shard}: {exn}") from None
        except (OSError, tarfile.TarError):
            continue


def _check_manifests(shards: Sequence[str], flag: str) -> list[str]:
    """Notes on shards read unchecked (no manifest); InputError when a manifest disagrees."""
    from lightning_canon.data.manifest import ManifestError, check_shards

    try:
        return [f"{flag}: {note}" for note in check_shards(shards)]
    except ManifestError as exn:
        raise InputError(f"{flag}: {exn}") from None


def _skip_report(collected: dict[str, Any]) -> dict[str, Any]:
    """``{"total", "by_kind", "examples"}``: the skips of one :func:`collect_predictions` run."""
    return {
        "total": int(collected["skipped"]),
        "by_kind": dict(collected["skipped_by_kind"]),
        "examples": dict(collected["skip_examples"]),
    }


def kinds_text(by_kind: dict[str, int]) -> str:
    """Skip counts by kind as one phrase (``"nonfinite 2, corrupt 1"``; ``"none"``)."""
    return ", ".join(f"{kind} {n}" for kind, n in by_kind.items() if n) or "none"


def _skip_lines(name: str, skipped: dict[str, Any]) -> list[str]:
    """One warning line per kind of skip in one set."""
    from lightning_canon.data.pipeline import SKIP_KINDS

    return [
        f"{name}: {n} sample(s) skipped for {SKIP_KINDS[kind]}; first: "
        f"{skipped['examples'].get(kind, '?')}"
        for kind, n in skipped["by_kind"].items()
        if n
    ]


def _count_views(shards: Sequence[str], limit: int | None) -> int | None:
    """Views in the first ``limit`` groups of ``shards`` (from their meta.json), for tqdm."""
    total = groups = 0
    try:
        for shard in shards:
            with tarfile.open(shard) as tar:
                for member in tar:
                    if not member.name.endswith(".meta.json"):
                        continue
                    if limit is not None and groups >= limit:
                        return total
                    handle = tar.extractfile(member)
                    meta = json.loads(handle.read()) if handle is not None else {}
                    total += int(meta.get("num_views", 1))
                    groups += 1
    except (OSError, tarfile.TarError, ValueError):
        return None
    return total


# ------------------------------------------------------------------------------- predictions
_POSE_KEYS = {  # row key -> (predict_step key, dtype)
    "R_pred": ("R", "double"),
    "ok": ("ok", "bool"),
    "num_inliers": ("num_inliers", "long"),
    "inlier_ratio": ("inlier_ratio", "double"),
    "entropy": ("entropy", "double"),
}


def _pose_collector(bar: Any) -> Any:
    """A callback keeping each predicted batch's poses with its ground truth and names."""
    import torch
    from lightning.pytorch import Callback

    from lightning_canon.data import schema

    class PoseCollector(Callback):
        def __init__(self) -> None:
            self.rows: dict[str, list] = {k: [] for k in (*_POSE_KEYS, "R_gt", "symmetry", "view")}
            self.names: dict[str, list[str]] = {"category": [], "sequence_id": []}

        def on_predict_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, *_):
            B, V = batch[schema.BATCH_IMAGE].shape[:2]  # (B, V, 3, H, W)
            for key, (name, dtype) in _POSE_KEYS.items():
                self.rows[key].append(getattr(outputs[name].cpu(), dtype)())
            self.rows["R_gt"].append(batch[schema.BATCH_R_GT].flatten(0, 1).double().cpu())
            sym = torch.as_tensor(batch[schema.BATCH_SYMMETRY]).reshape(B).long().cpu()
            self.rows["symmetry"].append(sym.repeat_interleave(V))
            self.rows["view"].append(torch.arange(V).repeat(B))
            for key, field in (
                ("category", schema.BATCH_CATEGORY),
                ("sequence_id", schema.BATCH_SEQUENCE),
            ):
                self.names[key].extend(str(c) for c in batch[field] for _ in range(V))
            bar.update(B * V)

    return PoseCollector()


def _predict(module: Any, loader: Any, collector: Any) -> None:
    """``trainer.predict`` on the module's device, quiet: no skip or manifest warning per sample
    (the caller reports one line per kind), no Lightning banner; Ctrl-C stays a
    KeyboardInterrupt, and the module stays on its device (the trainer's teardown moves it to
    the CPU) in eval mode."""
    import logging
    import signal

    from lightning.pytorch import Trainer
    from lightning.pytorch.utilities.warnings import PossibleUserWarning

    from lightning_canon.data.manifest import ManifestWarning
    from lightning_canon.data.pipeline import CorruptSampleWarning

    device = module.device
    accelerator = {"cuda": "gpu"}.get(device.type, device.type)
    devices = [device.index or 0] if device.type == "cuda" else 1
    loggers = [logging.getLogger(name) for name in ("lightning.pytorch", "lightning.fabric")]
    levels = [log.level for log in loggers]
    sigint = signal.getsignal(signal.SIGINT)
    with warnings.catch_warnings():
        for category in (CorruptSampleWarning, ManifestWarning, PossibleUserWarning):
            warnings.filterwarnings("ignore", category=category)
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"lightning\.")
        try:
            for log in loggers:
                log.setLevel(logging.WARNING)
            trainer = Trainer(
                accelerator=accelerator,
                devices=devices,
                logger=False,
                callbacks=[collector],
                enable_checkpointing=False,
                enable_progress_bar=False,
                enable_model_summary=False,
                inference_mode=False,
            )
            trainer.predict(module, dataloaders=loader, return_predictions=False)
        except SystemExit:  # Lightning's answer to Ctrl-C
            raise KeyboardInterrupt from None
        finally:
            module.to(device).eval()
            signal.signal(signal.SIGINT, sigint)
            for log, level in zip(loggers, levels, strict=True):
                log.setLevel(level)


def collect_predictions(
    checkpoint: LoadedCheckpoint,
    shards: Sequence[str],
    batch_size: int = 8,
    limit: int | None = None,
    readout: str | None = None,
    num_workers: int = 0,
    progress: bool = True,
    desc: str = "evaluate",
) -> dict[str, Any]:
    """Single-view poses of every view of every group in ``shards``, with the ground truth.

    The poses are ``trainer.predict`` of the checkpoint's module
    (:meth:`~lightning_canon.training.module.CanonModule.predict_step`) on its device.

    Args:
        checkpoint: the loaded model.
        shards: evaluation shards with ``gt.json``.
        batch_size: groups per batch.
        limit: read at most this many groups (all views of each).
        readout: ``"argmax"`` or ``"expected"`` (the checkpoint's when None).
        num_workers: dataloader workers.
        progress: show a tqdm bar (stderr).
        desc: the bar's label.

    Returns:
        dict: ``R_pred`` (N, 3, 3) float64 ``R_cam_cube``, ``R_gt`` (N, 3, 3) float64
        ``R_cam_obj``, ``ok`` (N,) bool, ``symmetry`` (N,) int64, ``num_inliers`` (N,),
        ``inlier_ratio`` (N,), ``entropy`` (N,), ``category``/``sequence_id`` (N lists),
        ``view`` (N,) index within its group, ``skipped`` (samples skipped as unreadable or
        invalid), ``skipped_by_kind`` (kind -> count, kinds of
        :data:`~lightning_canon.data.pipeline.SKIP_KINDS`) and ``skip_examples`` (kind -> the
        first skip's message). No warning is shown per skipped sample: the caller reports them.

    Raises:
        InputError: no view with ground truth could be read.
    """
    import torch
    from tqdm.auto import tqdm

    dm = checkpoint.eval_datamodule(shards, batch_size, limit, num_workers)
    bar = tqdm(
        total=_count_views(shards, limit) if progress else None,
        desc=desc,
        unit="img",
        disable=not progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    collector = _pose_collector(bar)
    module = checkpoint.module
    try:
        with _module_settings(module, readout=readout):
            loader = dm.eval_dataloader(",".join(shards), with_ground_truth=True, views="all")
            _predict(module, loader, collector)
    finally:
        bar.close()
    if not collector.names["category"]:
        raise InputError(
            f"no evaluation sample with ground truth could be read from {len(shards)} shard(s) "
            f"({dm.skipped} skipped: {kinds_text(dm.skip_counter.by_kind)}); "
            "evaluation shards must hold gt.json members "
            f"(first shard: {shards[0]})"
        )
    out: dict[str, Any] = {k: torch.cat(v) for k, v in collector.rows.items()}
    out.update(collector.names)
    out["skipped"] = int(dm.skipped)
    out["skipped_by_kind"] = dm.skip_counter.by_kind
    out["skip_examples"] = dm.skip_counter.examples
    return out


# ----------------------------------------------------------------------------------- metrics
def _mapping_info(mp: dict[str, Any], mappings: Any, inlier_deg: float) -> dict[str, Any]:
    """The report's ``mapping`` entry: status, counts, each category's fitted B and its angle to
    the pooled one, and ``frame_shared30`` (:func:`~lightning_canon.eval.protocol.frame_shared`)."""
    from collections import Counter

    from lightning_canon.eval.protocol import frame_shared, mapping_angles

    ok = mp["ok"]
    info: dict[str, Any] = {
        "status": "fitted",
        "num_images": int(ok.numel()),
        "num_ok": int(ok.sum()),
        "inlier_deg": inlier_deg,
        "categories": {},
        "global_B": None if mappings.global_B is None else mappings.global_B.tolist(),
        "frame_shared30": None,
    }
    if not bool(ok.any()):
        info["status"] = "failed: PnP failed on every mapping image; identity used"
        return info
    rows = list(zip(mp["category"], mp["symmetry"].tolist(), ok.tolist(), strict=True))
    counts = {c: Counter(s for name, s, _ in rows if name == c) for c in set(mp["category"])}
    # the most frequent class; symmetry_counts has each sample's class
    classes = {c: n.most_common(1)[0][0] for c, n in counts.items()}
    angles = mapping_angles(mappings, classes)
    for name in sorted(counts):
        B = mappings.per_category.get(name)
        info["categories"][name] = {
            "B": None if B is None else B.tolist(),
            "angle_to_global_deg": angles.get(name),
            "symmetry_class": classes[name],
            "symmetry_counts": {str(s): counts[name][s] for s in sorted(counts[name])},
            "num_images": sum(counts[name].values()),
            "num_ok": sum(1 for c, _, o in rows if c == name and o),
        }
    info["frame_shared30"] = frame_shared(angles, classes, 30.0)
    return info


def _finite(value: Any) -> Any:
    """JSON-safe: NaN and inf become None, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


# ------------------------------------------------------------------------------------ output
def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    def cell(v: Any) -> Any:
        if isinstance(v, float):
            return "" if not math.isfinite(v) else f"{v:.6g}"
        return v

    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows([[cell(v) for v in row] for row in rows])


def _plot(path: Path, report: dict[str, Any]) -> None:
    # A bare Figure on the Agg canvas: no pyplot, no global backend switch.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    headline = report["headline_protocol"]
    per_sym = report["results"][headline]["symmetric"]["per_symmetry_class"]
    oracle = report["results"]["oracle"]["symmetric"]["per_symmetry_class"]
    classes = sorted(per_sym, key=int)
    labels = [
        f"class {c}\n({'continuous' if c == '0' else 'none' if c == '1' else c + '-fold'})"
        f"\nn={per_sym[c]['count']}"
        for c in classes
    ]
    x = np.arange(len(classes))
    fig = Figure(figsize=(max(4.0, 1.6 * len(classes) + 2), 3.6), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    width = 0.27
    for i, (key, source, name, hatch) in enumerate(
        [
            ("acc15", per_sym, f"Acc@15 ({headline})", None),
            ("acc30", per_sym, f"Acc@30 ({headline})", None),
            ("acc30", oracle, "Acc@30 (ORACLE)", "//"),
        ]
    ):
        values = [source[c][key] or 0.0 for c in classes]
        ax.bar(
            x + (i - 1) * width, values, width, label=name, hatch=hatch, alpha=0.6 if hatch else 1.0
        )
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("accuracy (symmetry-aware)")
    ax.set_title(f"{report['benchmark']}: accuracy per symmetry class", fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path)


def _write_outputs(out: Path, report: dict[str, Any], ev: dict[str, Any], errs: dict) -> dict:
    from lightning_canon.eval.protocol import ERRORS

    out.mkdir(parents=True, exist_ok=True)
    files = {
        "summary_json": str(out / "summary.json"),
        "summary_csv": str(out / "summary.csv"),
        "per_category_csv": str(out / "per_category.csv"),
        "per_image_csv": str(out / "per_image.csv"),
        "plot": str(out / "accuracy_by_symmetry.png"),
    }
    report["files"] = files
    protocols = list(report["results"])  # in PROTOCOLS order

    stats = ("count", "median_deg", "acc15", "acc30")
    header = ["benchmark", "protocol", "error", "scope", *stats, "pnp_failure_rate"]
    rows = []
    for p in protocols:
        for e in ERRORS:
            res = report["results"][p][e]
            scopes = [("overall", res["overall"]), ("category_mean", res["category_mean"])]
            scopes += [(f"symmetry_{s}", v) for s, v in sorted(res["per_symmetry_class"].items())]
            for scope, st in scopes:
                rows.append([report["benchmark"], p, e, scope, *(st[k] for k in stats)])
                rows[-1].append(report["pnp_failure_rate"])
    _write_csv(Path(files["summary_csv"]), header, rows)

    about = ("symmetry_class", "num_images", "pnp_failure_rate", "mapping_source")
    header = ["category", *about, "protocol", "error", *stats[1:]]
    rows = []
    for name, cat in sorted(report["per_category"].items()):
        for p in protocols:
            for e in ERRORS:
                st = report["results"][p][e]["per_category"][name]
                rows.append([name, *(cat[k] for k in about), p, e, *(st[k] for k in stats[1:])])
    _write_csv(Path(files["per_category_csv"]), header, rows)

    err_cols = [(p, e) for p in protocols for e in ERRORS]
    columns = {  # column -> one value per image
        "sequence_id": ev["sequence_id"],
        "view": ev["view"].tolist(),
        "category": ev["category"],
        "symmetry_class": ev["symmetry"].tolist(),
        "ok": ev["ok"].long().tolist(),
        **{k: ev[k].tolist() for k in ("num_inliers", "inlier_ratio", "entropy")},
        **{f"{p}_{e}_deg": errs[p][e].tolist() for p, e in err_cols},
    }
    rows = list(zip(*columns.values(), strict=True))
    _write_csv(Path(files["per_image_csv"]), list(columns), rows)
    _plot(Path(files["plot"]), report)
    Path(files["summary_json"]).write_text(json.dumps(_finite(report), indent=2) + "\n")
    return files


# --------------------------------------------------------------------------------- evaluate
def _untrained_copy(checkpoint: LoadedCheckpoint, seed: int, device: str) -> LoadedCheckpoint:
    """``checkpoint`` with its module rebuilt from the stored hyperparameters at random init."""
    import dataclasses

    import torch

    hparams = dict(checkpoint.hyper_parameters)
    instantiator = hparams.pop("_instantiator", None)
    cls = type(checkpoint.module)
    with torch.random.fork_rng(devices=[]):  # the caller's random state is left as it was
        torch.manual_seed(seed)
        if instantiator is not None:
            from lightning.pytorch.cli import instantiate_module

            module = instantiate_module(cls, hparams)
        else:
            module = cls(**hparams)
    module = module.to(device).eval()
    return dataclasses.replace(checkpoint, module=module, global_step=0)


@contextlib.contextmanager
def _module_settings(
    module: Any, mask_threshold: float | None = None, readout: str | None = None
) -> Iterator[float]:
    """Run with ``module``'s foreground threshold and readout overridden (None: its own), then
    restore them; yields the threshold in use."""
    previous = float(module.hparams.mask_threshold), module.readout
    module.hparams.mask_threshold = previous[0] if mask_threshold is None else float(mask_threshold)
    module.readout = readout or previous[1]
    try:
        yield float(module.hparams.mask_threshold)
    finally:
        module.hparams.mask_threshold, module.readout = previous


def evaluate(
    ckpt: str | Path | LoadedCheckpoint,
    data: str,
    mapping_from: str | None = None,
    out: str | Path | None = None,
    benchmark: str = "synthetic",
    readout: str | None = None,
    limit: int | None = None,
    mapping_limit: int | None = None,
    batch_size: int = 8,
    split: str | None = None,
    crop_size: int | None = None,
    crop_padding: float | None = None,
    num_workers: int = 0,
    device: str = "cpu",
    trust_checkpoint: bool = False,
    inlier_deg: float = 30.0,
    progress: bool = True,
    mask_threshold: float | None = None,
    untrained: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    """Evaluate single-view pose on ``data`` with the paper's protocol (module docstring).

    Args:
        ckpt: checkpoint path, or an already loaded :class:`LoadedCheckpoint`.
        data: evaluation shards (folder, glob, brace pattern or comma list) with ground truth.
        mapping_from: training shards with ground truth to fit the per-category convention
            mapping on; None reports only the unmapped and ORACLE numbers.
        out: folder for the CSV/JSON/PNG files, or None to write nothing.
        benchmark: name recorded in the report (any string; ``"synthetic"`` by default).
        readout: ``"argmax"`` or ``"expected"`` (the checkpoint's when None).
        limit: at most this many evaluation groups (all views of each).
        mapping_limit: at most this many mapping groups (default: ``limit``).
        batch_size: groups per batch.
        split: for a folder ``data``, read ``<split>-*.tar``.
        crop_size: override the network crop size stored in the checkpoint.
        crop_padding: override the crop padding.
        num_workers: dataloader workers.
        device: torch device.
        trust_checkpoint: allow checkpoints that need full unpickling.
        inlier_deg: inlier threshold of the robust mapping fit.
        progress: show progress bars.
        mask_threshold: overrides the checkpoint's foreground threshold on
            ``sigmoid(mask_logits)``; 0 uses every valid crop pixel (the mask head ignored).
        untrained: rebuild the checkpoint's network with fresh random weights (``seed``)
            instead of loading its weights: the untrained baseline of the same network,
            evaluated the same way.
        seed: the random initialisation of ``untrained``.

    Returns:
        The report (also ``out/summary.json``): ``results[protocol][error]`` with
        ``overall``, ``category_mean``, ``per_category`` and ``per_symmetry_class`` statistics
        (``median_deg``, ``acc15``, ``acc30``, ``count``), ``headline_protocol``, ``mapping``,
        ``per_category`` (symmetry class, images, PnP failure rate, mapping source),
        ``pnp_failure_rate``, ``num_images``, ``warnings`` and ``files``.
    """
    import torch

    from lightning_canon.eval import protocol

    if readout is not None and readout not in ("argmax", "expected"):
        raise InputError(f"--readout must be 'argmax' or 'expected', got {readout!r}")
    for name, value in (("--limit", limit), ("--mapping-limit", mapping_limit)):
        if value is not None and value < 1:
            raise InputError(f"{name} must be >= 1, got {value}")
    if batch_size < 1:
        raise InputError(f"--batch-size must be >= 1, got {batch_size}")
    if num_workers < 0:
        raise InputError(f"--num-workers must be >= 0, got {num_workers}")
    if mask_threshold is not None and not 0.0 <= mask_threshold < 1.0:
        raise InputError(f"--mask-threshold must be in [0, 1), got {mask_threshold}")
    check_crop_size(crop_size)
    if not isinstance(ckpt, LoadedCheckpoint):
        check_device(device)
    data_shards = resolve_shards(data, "data", split)
    mapping_shards = resolve_shards(mapping_from, "mapping") if mapping_from else None
    check_shards_safe(data_shards, "--data")
    check_shards_safe(mapping_shards or [], "--mapping-from")
    notices = _check_manifests(data_shards, "--data")  # printed once the sets are read
    if mapping_shards is not None:
        notices += _check_manifests(mapping_shards, "--mapping-from")
    if out is not None:
        check_output_folder(out)
    checkpoint = (
        ckpt
        if isinstance(ckpt, LoadedCheckpoint)
        else load_checkpoint(ckpt, trust_checkpoint, device, crop_size, crop_padding)
    )
    if untrained:
        checkpoint = _untrained_copy(checkpoint, seed, device)
    readout = readout or checkpoint.module.readout
    warn: list[str] = []
    if checkpoint.crop_warning:
        warn.append(checkpoint.crop_warning)

    # A caller's LoadedCheckpoint (the sweep reuses one across splits) keeps its own threshold.
    with _module_settings(checkpoint.module, mask_threshold) as used_threshold:
        mappings = None
        if mapping_shards is not None:
            mp = collect_predictions(
                checkpoint,
                mapping_shards,
                batch_size,
                mapping_limit if mapping_limit is not None else limit,
                readout,
                num_workers,
                progress,
                desc="mapping set",
            )
            mappings = protocol.fit_mappings(protocol.PosePredictions.of(mp), inlier_deg)
            mapping_info = _mapping_info(mp, mappings, inlier_deg)
            mapping_info["shards"] = mapping_shards
            mapping_info["skipped_samples"] = int(mp["skipped"])
            if not mapping_info["status"].startswith("fitted"):
                warn.append(mapping_info["status"])
        else:
            warn.append(NO_MAPPING_WARNING)
            mapping_info = {"status": "absent", "shards": None}

        ev = collect_predictions(
            checkpoint, data_shards, batch_size, limit, readout, num_workers, progress, "evaluate"
        )
    if mapping_shards is None:
        print(NO_MAPPING_WARNING, file=sys.stderr)
    skipped = {
        "evaluation": _skip_report(ev),
        "mapping": _skip_report(mp) if mapping_shards is not None else None,
    }
    for name, label in (("mapping", "mapping set"), ("evaluation", "evaluation set")):
        notices += _skip_lines(label, skipped[name]) if skipped[name] else []
    for line in notices:  # unchecked shards, and one line per kind of skip and set
        print(f"WARNING: {line}", file=sys.stderr)
    warn += notices
    preds = protocol.PosePredictions.of(ev)
    scores = protocol.score(preds, mappings)
    sources = {} if mappings is None else protocol.mapping_sources(preds.category, mappings)
    oracle_choice = {
        name: {"index": None, "B": None}
        if best is None
        else {"index": int(best.index), "B": best.B.tolist()}
        for name, best in scores.oracle.items()
    }
    per_category = {}
    for name in sorted(set(preds.category)):
        sel = torch.tensor([c == name for c in preds.category], dtype=torch.bool)
        per_category[name] = {
            "symmetry_class": int(preds.symmetry[sel][0]),
            "num_images": int(sel.sum()),
            "pnp_failure_rate": float(1.0 - preds.ok[sel].double().mean()),
            "mapping_source": sources.get(name, "absent"),
            "oracle_cube_rotation": oracle_choice[name]["index"],
        }
    report: dict[str, Any] = {
        "benchmark": benchmark,
        "checkpoint": str(checkpoint.path),
        "global_step": checkpoint.global_step,
        "untrained": bool(untrained),
        "mask_threshold": used_threshold,
        "readout": readout,
        "crop_size": checkpoint.crop_size,
        "crop_padding": checkpoint.crop_padding,
        "data": {"spec": str(data), "shards": data_shards},
        "mapping_from": None if mapping_from is None else str(mapping_from),
        "mapping": mapping_info,
        "headline_protocol": "mapped" if mapping_shards is not None else "unmapped",
        "num_images": len(preds.category),
        "pnp_failure_rate": float(1.0 - preds.ok.double().mean()),
        "skipped_samples": int(ev["skipped"]),
        "skipped": skipped,
        "thresholds_deg": list(protocol.THRESHOLDS),
        "oracle_note": ORACLE_NOTE,
        "oracle_choice": oracle_choice,
        "results": scores.results,
        "per_category": per_category,
        "warnings": warn,
    }
    if out is not None:
        _write_outputs(Path(out), report, ev, scores.errors)
    return _finite(report)
