"""The ablation study: train every row under one budget at one or more seeds, evaluate, tabulate.

Usage::

    python -m lightning_canon.sweep --base configs/study.yaml --grid configs/ablations/ \
        --out results/study [--rows full,no_pca,...] [--max-steps N] [--seed S | --seeds 0,1,2] \
        [--jobs N] [--dry-run] [--resume]

Rows (docs/study.md):

- ``full``: the base config alone;
- one row per ``*.yaml`` diff in ``--grid`` (the paper's Table 3: ``no_pca``, ``sphere``,
  ``no_alignment``, ``k2``, ``k1``), named after the file;
- one row per ``*.yaml`` diff in ``--mesh-dir`` (default: the folder named after the base,
  ``configs/study/``: ``mesh_n6``, ``mesh_n10``, ``mesh_n14``). A diff that changes nothing in
  the base (``mesh_n6`` on ``configs/study.yaml``) is not trained again: it reuses ``full``
  (at the same seed).

The same machinery runs the data-scale study (``--base configs/study_transfer.yaml --grid
configs/scale/``): its rows differ in ``data.train_categories``, the first 2, 5, 10, 20
training categories of the transfer world and single categories (the per-category control,
Ours^cat); the held-out categories are the same for every row. A run's training categories
(:func:`training_categories`) also restrict its ``val`` and mapping shards in the evaluation,
as they do in training.

Every row runs at every seed. A run is one (row, seed) pair with its own folder, ``RUN``:
``OUT/<row>`` when the sweep has one seed (``--seed S``, or the base's ``seed_everything``
when neither flag is given), ``OUT/<row>/seed<S>`` when ``--seeds`` names several. Each run is
one subprocess::

    python train.py fit --config BASE [--config OVERRIDE ...] [--config DIFF] \
        [--seed_everything S] [--trainer.max_steps N] \
        --trainer.default_root_dir RUN --trainer.logger '[CSVLogger in RUN/train]'

whose resolved ``config.yaml`` is copied to ``RUN/config.yaml``. Its last checkpoint (a
fixed budget; no checkpoint is picked by a validation score) is evaluated with
:func:`lightning_canon.eval.evaluation.evaluate` on held-out instances (``data.val_shards``, split
``val``) and on held-out categories (``data.heldout_shards``, split ``heldout``), with the
convention mapping fitted on training sequences (``data.mapping_shards``; a held-out category
gets the one pooled over the asymmetric training categories). When the config also names
``data.heldout_mapping_shards`` (other sequences of the held-out categories), the held-out
categories are scored once more with each one's own convention mapping fitted there (split
``heldout_own``: the paper's protocol, which maps every benchmark category on its own training
split whether the model trained on it or not). The numbers are the headline protocol:
``mapped`` predictions, symmetry-aware error. ``--jobs N`` runs up to N training subprocesses
at once; the runs are evaluated in this process one after the other, in table order, while
later trainings go on, so the outputs do not depend on N.

Outputs in ``--out``: ``table.csv`` (one line per row x split; with several seeds, one line per
row x split x seed and the row's ``mean``, ``std`` and ``worst`` lines), ``table.png`` (grouped
bars of Acc@30; with several seeds at the mean, with std error bars and the worst seed
marked), ``summary.md``, ``study.json`` (one record per row x seed x split:
:data:`STUDY_RECORD_KEYS`), ``sweep.json`` (settings and timings), and per run
``config.yaml``, ``train.log``, ``result.json``, ``train/`` (the Lightning run) and
``eval/<split>/`` (the evaluation's own CSV/JSON/PNG files). When the runs differ in their
number of training categories, also ``scale.csv`` and ``scale.png`` (:func:`scale_lines`:
held-out-category accuracy against that number), and with runs trained on one category,
``control.csv`` (:func:`control_lines`: each against the category-agnostic run on its
category); ``summary.md`` then has a section for each. ``--resume`` skips runs whose
``result.json`` records a finished run of the same command (and evaluates the splits its
config asks for and its result lacks, :func:`wanted_splits`); a failed run is reported,
recorded and retried on resume, and the sweep goes on. Exit code: 0 when every run finished,
1 when one failed, 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from lightning_canon.command_line import OneLineArgumentParser

__all__ = [
    "CONTROL_COLUMNS",
    "SCALE_COLUMNS",
    "SEED_TABLE_COLUMNS",
    "STUDY_RECORD_KEYS",
    "TABLE_COLUMNS",
    "Row",
    "SeedStats",
    "aggregate",
    "control_lines",
    "main",
    "parse_seeds",
    "plan_rows",
    "result_splits",
    "row_command",
    "run_dir",
    "run_sweep",
    "scale_lines",
    "seed_table_lines",
    "study_records",
    "table_lines",
    "training_categories",
    "wanted_splits",
]

REPO = Path(__file__).resolve().parents[1]
TRAIN_SCRIPT = REPO / "train.py"
FULL = "full"
# The paper's Table 3 order; grid files not listed here follow, sorted by name.
GRID_ORDER = ("no_pca", "sphere", "no_alignment", "k2", "k1")
SPLITS = ("val", "heldout")
# The held-out categories again, each mapped with its own convention mapping fitted on
# data.heldout_mapping_shards (the paper's protocol for benchmark categories); evaluated only
# for runs whose config names those shards.
OWN_SPLIT = "heldout_own"
OWN_MAPPING_SHARDS = "heldout_mapping_shards"
SPLIT_SHARDS = {"val": "val_shards", "heldout": "heldout_shards", OWN_SPLIT: "heldout_shards"}
SYMMETRY_CLASSES = ("0", "1", "2", "4")
ASYMMETRIC = "1"
HEADLINE = ("mapped", "symmetric")
TABLE_COLUMNS = (
    "row",
    "split",
    "status",
    "acc30",
    "acc30_asymmetric",
    "acc30_sym0",
    "acc30_sym2",
    "acc30_sym4",
    "category_mean_acc30",
    "median_deg",
    "acc15",
    "pnp_failure_rate",
    "num_images",
    "frame_agree30",
    "frame_shared30",
    "train_wall_s",
    "eval_wall_s",
    "steps",
    "same_as",
    "diffs",
)
# table.csv of a sweep at several seeds: per row x split, one line per seed (stat "seed"), then
# the "mean", "std" and "worst" lines over the seeds that finished ("n_seeds" of them).
SEED_TABLE_COLUMNS = (*TABLE_COLUMNS[:2], "stat", "seed", "n_seeds", *TABLE_COLUMNS[2:])
STATS = ("mean", "std", "worst")
# The aggregated columns and which end is worse: the worst seed has the lowest accuracy, the
# highest error, failure rate and time.
HIGHER_IS_BETTER = (
    "acc30",
    "acc30_asymmetric",
    "acc30_sym0",
    "acc30_sym2",
    "acc30_sym4",
    "category_mean_acc30",
    "acc15",
    "frame_agree30",
    "frame_shared30",
)
LOWER_IS_BETTER = ("median_deg", "pnp_failure_rate", "train_wall_s", "eval_wall_s")
# Columns every seed shares (the same evaluation set, the same budget): stated, not averaged.
COMMON_COLUMNS = ("num_images", "steps", "same_as", "diffs")
STUDY_RECORD_KEYS = (
    "row",
    "seed",
    "split",
    "acc30",
    "acc30_asymmetric",
    "median_deg",
    "frame_agree30",
)
EXIT_OK, EXIT_FAILED_ROW, EXIT_BAD_INPUT = 0, 1, 2


class SweepError(Exception):
    """Bad arguments or inputs: reported as one line, exit code 2."""


@dataclass(frozen=True)
class Row:
    """One row of the study.

    Attributes:
        name: the row's name (``full`` or the diff file's stem).
        diffs: config files stacked after the base and overrides (empty for ``full``).
        same_as: the row whose run this one reuses, because its diffs change nothing.
    """

    name: str
    diffs: tuple[Path, ...] = ()
    same_as: str | None = None


@dataclass
class SweepSettings:
    """What every row shares.

    Attributes:
        base: the full base config.
        out: output folder.
        overrides: config files stacked after the base and before each row's diff.
        max_steps: training budget (the base's when None).
        seeds: the ``seed_everything`` of each run of a row; ``(None,)``: the base's. With
            more than one, each run has its own folder (:func:`run_dir`).
        eval_limit: evaluation groups per split (all views of each), None for all.
        mapping_limit: training groups for the convention mapping, None for all.
        eval_batch_size: groups per evaluation batch.
        row_timeout: seconds before a training subprocess is stopped, None for no limit.
        jobs: training subprocesses at once (the evaluations run one at a time, here).
        python: the interpreter that runs ``train.py``.
        train_script: the training entry point.
    """

    base: Path
    out: Path
    overrides: tuple[Path, ...] = ()
    max_steps: int | None = None
    seeds: tuple[int | None, ...] = (None,)
    eval_limit: int | None = 160
    mapping_limit: int | None = 160
    eval_batch_size: int = 8
    row_timeout: float | None = None
    jobs: int = 1
    python: str = field(default_factory=lambda: sys.executable)
    train_script: Path = TRAIN_SCRIPT


# ---------------------------------------------------------------------------------- planning
def _natural_key(path: Path) -> list[Any]:
    """``mesh_n6`` before ``mesh_n10``: digit runs compare as numbers."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.stem)]


def _yaml_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise SweepError(f"{folder} is not a folder of config diffs")
    return sorted(folder.glob("*.yaml"), key=_natural_key)


def _load_yaml(path: Path) -> dict[str, Any]:
    """The config file with the ``base:`` chain it names merged under it."""
    import yaml

    from lightning_canon.config_files import ConfigBaseError, config_stack, read_config

    merged: dict[str, Any] = {}
    try:
        for file in config_stack(path):
            merged = _merge(merged, read_config(file)[0])
    except ConfigBaseError as exn:
        raise SweepError(str(exn)) from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exn:
        raise SweepError(f"cannot read config {path}: {' '.join(str(exn).split())}") from None
    return merged


def _merge(base: dict[str, Any], diff: dict[str, Any]) -> dict[str, Any]:
    """Nested dicts merge key by key; anything else (lists included) is replaced, and so is a
    class whose ``class_path`` the diff changes (jsonargparse drops its old ``init_args``)."""
    merged = dict(base)
    for key, value in diff.items():
        old = merged.get(key)
        if (
            isinstance(value, dict)
            and isinstance(old, dict)
            and value.get("class_path", old.get("class_path")) == old.get("class_path")
        ):
            merged[key] = _merge(old, value)
        else:
            merged[key] = value
    return merged


def _changes_nothing(diff: dict[str, Any], base: dict[str, Any]) -> bool:
    """True when every leaf of ``diff`` already has that value in ``base``."""
    for key, value in diff.items():
        if key not in base:
            return False
        if isinstance(value, dict) and isinstance(base[key], dict):
            if not _changes_nothing(value, base[key]):
                return False
        elif value != base[key]:
            return False
    return True


def plan_rows(
    base: str | Path,
    grid: str | Path,
    mesh_dir: str | Path | None = None,
    overrides: Sequence[str | Path] = (),
    select: Sequence[str] | None = None,
) -> list[Row]:
    """The study's rows, in table order: ``full``, the grid's diffs, the mesh diffs.

    Args:
        base: the full base config.
        grid: folder of ablation diffs (one row per ``*.yaml``).
        mesh_dir: folder of mesh-size diffs; default: the folder named after the base
            (``configs/study/`` for ``configs/study.yaml``), skipped when absent.
        overrides: configs stacked after the base for every row (used for the no-op check).
        select: row names to keep (all when None), in table order.

    Returns:
        The rows; a row whose diffs change nothing in base + overrides reuses ``full`` when
        ``full`` is selected.

    Raises:
        SweepError: a missing base or grid, two rows with one name, an unknown selected row.
    """
    base = Path(base)
    if not base.is_file():
        raise SweepError(f"--base {base}: no such config file")
    grid_files = _yaml_files(Path(grid))
    order = {name: i for i, name in enumerate(GRID_ORDER)}
    grid_files.sort(key=lambda p: (order.get(p.stem, len(order)), _natural_key(p)))
    if mesh_dir is None:
        default = base.with_suffix("")
        mesh_files = _yaml_files(default) if default.is_dir() else []
    else:
        mesh_files = _yaml_files(Path(mesh_dir))

    resolved_base = _load_yaml(base)
    for path in overrides:
        resolved_base = _merge(resolved_base, _load_yaml(Path(path)))
    rows = [Row(FULL)]
    for path in [*grid_files, *mesh_files]:
        noop = _changes_nothing(_load_yaml(path), resolved_base)
        rows.append(Row(path.stem, (path,), FULL if noop else None))
    names = [r.name for r in rows]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise SweepError(f"two diff files give the same row name: {', '.join(duplicates)}")
    if select is not None:
        unknown = [s for s in select if s not in names]
        if unknown:
            raise SweepError(
                f"--rows: unknown row(s) {', '.join(unknown)}; the rows are {', '.join(names)}"
            )
        rows = [r for r in rows if r.name in select]
    if FULL not in {r.name for r in rows}:
        rows = [Row(r.name, r.diffs) for r in rows]
    return rows


def _display(path: Path | str) -> str:
    """A path as the user would type it: relative to the working directory when inside it."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def run_dir(settings: SweepSettings, row: str, seed: int | None) -> Path:
    """The folder of one run: ``OUT/<row>`` with one seed, ``OUT/<row>/seed<S>`` with several."""
    if len(settings.seeds) == 1:
        return settings.out / row
    return settings.out / row / f"seed{seed}"


def _stored_frame_shared(folder: Path) -> float | None:
    """``frame_shared30`` from a run's stored evaluation report (its mapping's B matrices), for
    reports written before they held it."""
    import torch

    from lightning_canon.eval.protocol import ConventionMappings, frame_shared, mapping_angles

    try:
        mapping = json.loads((folder / "eval" / "val" / "summary.json").read_text())["mapping"]
    except (OSError, ValueError, KeyError):
        return None
    fitted = {c: v for c, v in mapping.get("categories", {}).items() if v.get("B") is not None}
    if mapping.get("global_B") is None or not fitted:
        return None
    B = {c: torch.tensor(v["B"], dtype=torch.float64) for c, v in fitted.items()}
    mappings = ConventionMappings(B, torch.tensor(mapping["global_B"], dtype=torch.float64))
    classes = {c: int(v["symmetry_class"]) for c, v in fitted.items()}
    return frame_shared(mapping_angles(mappings, classes), classes)


def _train_dir(folder: Path) -> Path:
    return folder / "train" / "run"


def _last_logged(folder: Path, key: str = "val/frame_agree30") -> float | None:
    """The last value of ``key`` in the run's training ``metrics.csv`` (None if absent).

    Args:
        folder: the run's folder (:func:`run_dir`).
        key: the logged metric.
    """
    try:
        with open(_train_dir(folder) / "metrics.csv", newline="") as f:
            values = [r[key] for r in csv.DictReader(f) if r.get(key) not in (None, "")]
    except (OSError, KeyError, csv.Error):
        return None
    return float(values[-1]) if values else None


def row_command(row: Row, settings: SweepSettings, seed: int | None) -> list[str]:
    """The ``python train.py fit ...`` command of one row at one seed (module docstring)."""
    row_dir = run_dir(settings, row.name, seed)
    logger = [
        {
            "class_path": "lightning.pytorch.loggers.CSVLogger",
            "init_args": {"save_dir": str(row_dir), "name": "train", "version": "run"},
        }
    ]
    cmd = [settings.python, _display(settings.train_script), "fit"]
    for path in (settings.base, *settings.overrides, *row.diffs):
        cmd += ["--config", _display(path)]
    if seed is not None:
        cmd += ["--seed_everything", str(seed)]
    if settings.max_steps is not None:
        cmd += ["--trainer.max_steps", str(settings.max_steps)]
    cmd += ["--trainer.default_root_dir", str(row_dir)]
    cmd += ["--trainer.logger", json.dumps(logger, separators=(",", ":"))]
    return cmd


# ----------------------------------------------------------------------------------- running
def _fmt_duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes}m{seconds:02d}s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m"


def _say(message: str) -> None:
    print(message, flush=True)


def _tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return "(no log)"
    return "\n".join("    " + line for line in text[-lines:])


def _resolved_config(settings: SweepSettings) -> dict[str, Any]:
    """The base (with overrides) as the CLI resolves it (``--print_config``)."""
    import yaml

    cmd = [settings.python, str(settings.train_script), "fit"]
    for path in (settings.base, *settings.overrides):
        cmd += ["--config", str(path)]
    proc = subprocess.run([*cmd, "--print_config"], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SweepError(
            f"the base config does not parse ({shlex.join(cmd)} --print_config):\n"
            + proc.stderr[-2000:]
        )
    return yaml.safe_load(proc.stdout)


def _prepare_data(settings: SweepSettings) -> float:
    """Generate the synthetic data once, before the rows, so no row's time includes it.

    Returns:
        Seconds spent.
    """
    import importlib

    start = time.perf_counter()
    data = _resolved_config(settings).get("data") or {}
    class_path, init_args = data.get("class_path"), data.get("init_args") or {}
    if class_path and init_args.get("synthetic"):
        module_name, _, class_name = class_path.rpartition(".")
        datamodule = getattr(importlib.import_module(module_name), class_name)(**init_args)
        datamodule.prepare_data()
    return time.perf_counter() - start


# Training subprocesses now running (several under --jobs), so an interrupted sweep stops all.
_RUNNING: set[subprocess.Popen] = set()
_RUNNING_LOCK = threading.Lock()


def _stop_running() -> None:
    """Stop every training subprocess still running (their process groups: workers too)."""
    with _RUNNING_LOCK:
        running = list(_RUNNING)
    for proc in running:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass


def _train(row_dir: Path, settings: SweepSettings, cmd: list[str]) -> tuple[int | str, float]:
    """Run one training subprocess, logging to ``RUN/train.log``.

    Returns:
        The exit code (or ``"timeout"``) and the wall time in seconds.
    """
    # A retried row starts clean: no stale metrics or checkpoint from an earlier attempt.
    shutil.rmtree(row_dir / "train", ignore_errors=True)
    row_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    start = time.perf_counter()
    with open(row_dir / "train.log", "w") as log:
        log.write(f"$ {shlex.join(cmd)}\n")
        log.flush()
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        with _RUNNING_LOCK:
            _RUNNING.add(proc)
        try:
            code: int | str = proc.wait(timeout=settings.row_timeout)
        except subprocess.TimeoutExpired:
            # The run's own process group (its dataloader workers too), started above.
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            code = "timeout"
        except BaseException:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()
            raise
        finally:
            with _RUNNING_LOCK:
                _RUNNING.discard(proc)
    return code, time.perf_counter() - start


def _split_metrics(report: dict[str, Any]) -> dict[str, Any]:
    """The headline numbers of one evaluation report (mapped, symmetric)."""
    res = report["results"][HEADLINE[0]][HEADLINE[1]]
    per_sym = res["per_symmetry_class"]

    def acc30(cls: str) -> float | None:
        return per_sym[cls]["acc30"] if cls in per_sym else None

    return {
        "acc30": res["overall"]["acc30"],
        "acc30_asymmetric": acc30(ASYMMETRIC),
        **{f"acc30_sym{c}": acc30(c) for c in SYMMETRY_CLASSES if c != ASYMMETRIC},
        "category_mean_acc30": res["category_mean"]["acc30"],
        "median_deg": res["overall"]["median_deg"],
        "acc15": res["overall"]["acc15"],
        "pnp_failure_rate": report["pnp_failure_rate"],
        "num_images": report["num_images"],
        "per_symmetry_class": per_sym,
        "per_category": {
            c: {**v, **report["per_category"].get(c, {})} for c, v in res["per_category"].items()
        },
        "mapping_status": report["mapping"]["status"],
        # across the training categories of the mapping set: the same on every split
        "frame_shared30": report["mapping"].get("frame_shared30"),
        "warnings": report["warnings"],
        "global_step": report["global_step"],
    }


def _data_of(config: dict[str, Any]) -> dict[str, Any]:
    return (config.get("data") or {}).get("init_args") or {}


def wanted_splits(config: dict[str, Any]) -> tuple[str, ...]:
    """The splits a run is evaluated on: ``val`` and ``heldout``, and ``heldout_own`` when its
    config names ``data.heldout_mapping_shards``.

    Args:
        config: the run's resolved config (``config.yaml``).
    """
    return SPLITS + ((OWN_SPLIT,) if _data_of(config).get(OWN_MAPPING_SHARDS) else ())


def _own_mapping_shards(data: dict[str, Any], heldout: str) -> str:
    """``data.heldout_mapping_shards``, checked to share no shard with the scored ones."""
    from lightning_canon.data.pipeline import expand_shards

    own = data[OWN_MAPPING_SHARDS]
    scored = {os.path.abspath(s) for s in expand_shards(heldout, check_manifest=False)}
    shared = [s for s in expand_shards(own, check_manifest=False) if os.path.abspath(s) in scored]
    if shared:
        raise SweepError(
            f"data.{OWN_MAPPING_SHARDS} and data.{SPLIT_SHARDS['heldout']} share "
            f"{len(shared)} shard(s) (e.g. {shared[0]}): the held-out categories' own mapping "
            "must be fitted on sequences the evaluation does not score"
        )
    return own


def _evaluate(
    row_dir: Path,
    settings: SweepSettings,
    config: dict[str, Any],
    splits: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Evaluate the run's last checkpoint on ``splits`` (default :func:`wanted_splits`; module
    docstring)."""
    from lightning_canon.checkpoint import load_checkpoint
    from lightning_canon.eval.evaluation import evaluate

    data = _data_of(config)
    mapping_key = "mapping_shards" if data.get("mapping_shards") else "train_shards"
    mapping = data.get(mapping_key)
    if not mapping:
        raise SweepError("the run's config names no data.mapping_shards or data.train_shards")
    mapping = _category_restricted(data, mapping_key, mapping)
    ckpt_path = _train_dir(row_dir) / "checkpoints" / "last.ckpt"
    checkpoint = load_checkpoint(ckpt_path)
    metrics: dict[str, Any] = {}
    for split in wanted_splits(config) if splits is None else splits:
        key = SPLIT_SHARDS[split]
        shards = data.get(key)
        if not shards:
            raise SweepError(f"the run's config names no data.{key}")
        shards = _category_restricted(data, key, shards)
        report = evaluate(
            checkpoint,
            shards,
            mapping_from=_own_mapping_shards(data, shards) if split == OWN_SPLIT else mapping,
            out=row_dir / "eval" / split,
            limit=settings.eval_limit,
            mapping_limit=settings.mapping_limit,
            batch_size=settings.eval_batch_size,
            progress=False,
        )
        metrics[split] = _split_metrics(report)
        if split == OWN_SPLIT:  # its mapping set holds no training category
            metrics[split]["frame_shared30"] = None
    return metrics


def _category_restricted(data: dict[str, Any], key: str, shards: str) -> str:
    """``data.<key>`` as the run's datamodule reads it: with ``train_categories``, the training
    and validation sets keep only those categories' shards (as a comma list); the held-out
    categories' set is kept whole."""
    categories = data.get("train_categories")
    if not categories or key == SPLIT_SHARDS["heldout"]:
        return shards
    from lightning_canon.data.datamodule import category_shards
    from lightning_canon.data.pipeline import expand_shards

    return ",".join(category_shards(expand_shards(shards), list(categories), f"data.{key}"))


def training_categories(config: dict[str, Any]) -> list[str] | None:
    """The categories a run trained on: its ``data.train_categories``, else the categories of
    the ``train`` split in the manifests of its training shards' folders (in the manifests'
    order); None when neither says.

    Args:
        config: the run's resolved config (``config.yaml``).
    """
    data = (config.get("data") or {}).get("init_args") or {}
    if data.get("train_categories"):
        return list(data["train_categories"])
    from lightning_canon.data.pipeline import expand_shards

    try:
        shards = expand_shards(data.get("train_shards") or "", check_manifest=False)
    except (FileNotFoundError, ValueError):
        return None
    found: list[str] = []
    for folder in dict.fromkeys(os.path.dirname(shard) for shard in shards):
        try:
            manifest = json.loads((Path(folder) / "manifest.json").read_text())
            trained = manifest["splits"]["train"]["categories"]
            order = manifest.get("categories") or sorted(trained)
        except (OSError, ValueError, KeyError, TypeError):
            return None
        found += [c for c in order if c in trained and c not in found]
    return found or None


def _result_path(row_dir: Path) -> Path:
    return row_dir / "result.json"


def _read_result(row_dir: Path) -> dict[str, Any] | None:
    try:
        return json.loads(_result_path(row_dir).read_text())
    except (OSError, ValueError):
        return None


def _write_json(path: Path, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(value, indent=2, default=str) + "\n")
    tmp.replace(path)  # a result.json is either complete or absent


def _same_run(recorded: list[str], cmd: list[str]) -> bool:
    """The same command, the interpreter aside (a moved virtual environment is the same run)."""
    return list(recorded[1:]) == list(cmd[1:])


def _train_run(
    row: Row, seed: int | None, settings: SweepSettings, cmd: list[str]
) -> dict[str, Any]:
    """Train one row at one seed: its result so far, ``failed`` with the reason unless the
    training finished (then :func:`_evaluate_run` completes it). Never raises on a failed run."""
    row_dir = run_dir(settings, row.name, seed)
    result: dict[str, Any] = {
        "row": row.name,
        "status": "failed",
        "error": None,
        "command": cmd,
        "diffs": [_display(p) for p in row.diffs],
        "max_steps": settings.max_steps,
        "seed": seed,
        "train_wall_s": None,
        "eval_wall_s": None,
        "steps": None,
        "splits": {},
    }
    code, result["train_wall_s"] = _train(row_dir, settings, cmd)
    log = row_dir / "train.log"
    if code != 0:
        what = "ran past --row-timeout" if code == "timeout" else f"exited with code {code}"
        result["error"] = f"training {what}; see {_display(log)}"
        result["log_tail"] = _tail(log)
        return result
    saved = _train_dir(row_dir) / "config.yaml"
    if not saved.is_file():
        result["error"] = f"training wrote no config.yaml in {_display(saved.parent)}"
        return result
    shutil.copyfile(saved, row_dir / "config.yaml")
    result["status"] = "trained"
    return result


def _run_config(row_dir: Path) -> dict[str, Any]:
    """The run's resolved config, as its training wrote it (``RUN/config.yaml``)."""
    import yaml

    return yaml.safe_load((row_dir / "config.yaml").read_text())


def _evaluate_run(result: dict[str, Any], settings: SweepSettings) -> dict[str, Any]:
    """Evaluate a trained run (:func:`_train_run`) in this process; a failure is recorded."""
    if result["status"] != "trained":
        return result
    import warnings

    row_dir = run_dir(settings, result["row"], result["seed"])
    config = _run_config(row_dir)
    result["status"] = "failed"
    start = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result["splits"] = _evaluate(row_dir, settings, config)
    except Exception as exn:  # a failed row is recorded and the sweep goes on
        result["error"] = f"evaluation failed: {type(exn).__name__}: {' '.join(str(exn).split())}"
        return result
    finally:
        result["eval_wall_s"] = time.perf_counter() - start
    result["steps"] = result["splits"]["val"]["global_step"]
    result["frame_agree30"] = _last_logged(row_dir)
    result["train_categories"] = training_categories(config)
    result["status"] = "ok"
    return result


def _evaluate_new_splits(result: dict[str, Any], settings: SweepSettings) -> None:
    """For ``--resume``: evaluate the splits a finished run's config asks for
    (:func:`wanted_splits`) and its result has not, e.g. ``heldout_own`` after its shards were
    named; the result (and its ``result.json``) gains them, its ``eval_wall_s`` their time. A
    failure is reported and leaves the result as it was."""
    row_dir = run_dir(settings, result["row"], result.get("seed"))
    config = _run_config(row_dir)
    new = [s for s in wanted_splits(config) if s not in result["splits"]]
    if not new:
        return
    label = _label(settings, result["row"], result.get("seed"))
    _say(f"{label}: finished earlier; evaluating its new split(s) {', '.join(new)} ...")
    start = time.perf_counter()
    try:
        result["splits"].update(_evaluate(row_dir, settings, config, new))
    except Exception as exn:  # the run's earlier numbers stand
        _say(f"{label}: evaluating {', '.join(new)} failed: {type(exn).__name__}: {exn}")
        return
    result["eval_wall_s"] = (result.get("eval_wall_s") or 0.0) + time.perf_counter() - start
    _write_json(_result_path(row_dir), result)


def _alias(
    row: Row, seed: int | None, target: dict[str, Any], cmd: list[str], settings: SweepSettings
) -> dict[str, Any]:
    """The result of a row whose diffs change nothing: the target's numbers at the same seed,
    marked as such."""
    result = dict(target)
    result.update(
        row=row.name, same_as=row.same_as, command=cmd, diffs=[_display(p) for p in row.diffs]
    )
    source = run_dir(settings, target["row"], seed) / "config.yaml"
    if source.is_file():
        folder = run_dir(settings, row.name, seed)
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, folder / "config.yaml")
    return result


def _headline(result: dict[str, Any]) -> str:
    parts = []
    for split in (*SPLITS, OWN_SPLIT):
        m = result.get("splits", {}).get(split)
        if m:
            parts.append(f"{split} Acc@30 {_pct(m['acc30'])} (asym {_pct(m['acc30_asymmetric'])})")
    return ", ".join(parts)


def _label(settings: SweepSettings, row: str, seed: int | None) -> str:
    """How progress lines name a run: the row, and its seed when the sweep has several."""
    return row if len(settings.seeds) == 1 else f"{row} (seed {seed})"


def _order(results: Sequence[dict[str, Any]], rows: Sequence[Row]) -> list[dict[str, Any]]:
    """Results in table order: by row, then by seed as given."""
    position = {row.name: i for i, row in enumerate(rows)}
    return sorted(results, key=lambda r: position[r["row"]])  # stable: seeds keep their order


def run_sweep(rows: Sequence[Row], settings: SweepSettings, resume: bool = False) -> list[dict]:
    """Run, evaluate and tabulate ``rows`` at every seed; writes every output file (module
    docstring).

    The runs go seed by seed (every row at the first seed, then at the next), so an
    interrupted sweep leaves whole tables at the seeds it finished.

    Args:
        rows: from :func:`plan_rows`.
        settings: shared settings.
        resume: skip runs with a finished ``result.json`` of the same command.

    Returns:
        One result per row and seed, by row then seed (also ``RUN/result.json``).
    """
    out = settings.out
    out.mkdir(parents=True, exist_ok=True)
    sweep_start = time.perf_counter()
    runs = [(row, seed) for seed in settings.seeds for row in rows]
    commands = {(row.name, seed): row_command(row, settings, seed) for row, seed in runs}
    done: dict[tuple[str, int | None], dict[str, Any]] = {}
    if resume:
        for row, seed in runs:
            prior = _read_result(run_dir(settings, row.name, seed))
            if (
                prior
                and prior.get("status") == "ok"
                and _same_run(prior["command"], commands[row.name, seed])
            ):
                # results written before these columns
                source = run_dir(settings, prior.get("same_as") or row.name, seed)
                if prior.get("frame_agree30") is None:
                    prior["frame_agree30"] = _last_logged(source)
                missing = [m for m in prior["splits"].values() if "frame_shared30" not in m]
                if missing:  # one value for the run, from its stored mapping
                    shared = _stored_frame_shared(source)
                    for metrics in missing:
                        metrics["frame_shared30"] = shared
                done[row.name, seed] = prior
                if not prior.get("same_as"):
                    _evaluate_new_splits(prior, settings)
    to_train = [(r, s) for r, s in runs if (r.name, s) not in done and r.same_as is None]
    data_prep_s = 0.0
    if to_train:
        _say(f"sweep: preparing data for {len(to_train)} run(s) ...")
        data_prep_s = _prepare_data(settings)
        _say(f"sweep: data ready in {_fmt_duration(data_prep_s)}")

    results: list[dict[str, Any]] = []
    durations: list[float] = []
    left = len(to_train)
    # Up to settings.jobs trainings at once, started in table order, in threads that wait on
    # their subprocesses; each is evaluated here in table order, so the progress lines and
    # tables read the same for any --jobs.
    pool = ThreadPoolExecutor(max_workers=settings.jobs, thread_name_prefix="sweep-run")
    pending: dict[tuple[str, int | None], Future] = {
        (row.name, seed): pool.submit(_train_run, row, seed, settings, commands[row.name, seed])
        for row, seed in to_train
    }
    try:
        for i, (row, seed) in enumerate(runs, start=1):
            prefix = f"[{i}/{len(runs)}] {_label(settings, row.name, seed)}"
            folder = run_dir(settings, row.name, seed)
            if (row.name, seed) in done:
                result = done[row.name, seed]
                target = next(
                    (
                        r
                        for r in results
                        if r["row"] == result.get("same_as") and r.get("seed") == seed
                    ),
                    None,
                )
                if target is not None and set(target["splits"]) - set(result["splits"]):
                    result = _alias(row, seed, target, commands[row.name, seed], settings)
                    _write_json(_result_path(folder), result)
                _say(f"{prefix}: skipped (--resume: finished earlier) | {_headline(result)}")
            elif row.same_as is not None:
                target = next(
                    (r for r in results if r["row"] == row.same_as and r.get("seed") == seed), None
                )
                if target is None or target["status"] != "ok":
                    result = {
                        "row": row.name,
                        "status": "failed",
                        "same_as": row.same_as,
                        "seed": seed,
                        "error": f"its diff changes nothing and row {row.same_as!r} has no result",
                        "command": commands[row.name, seed],
                        "splits": {},
                    }
                    _say(f"{prefix}: FAILED: {result['error']}")
                else:
                    result = _alias(row, seed, target, commands[row.name, seed], settings)
                    why = "its diff changes nothing in the base"
                    _say(f"{prefix}: same run as {row.same_as} ({why})")
                _write_json(_result_path(folder), result)
            else:
                _say(f"{prefix}: training ... ({_display(folder / 'train.log')})")
                # Evaluated here, in the main thread, while the next trainings go on.
                result = _evaluate_run(pending[row.name, seed].result(), settings)
                _write_json(_result_path(folder), result)
                took = (result["train_wall_s"] or 0.0) + (result["eval_wall_s"] or 0.0)
                durations.append(took)
                left -= 1
                rounds = math.ceil(left / settings.jobs)  # runs left, settings.jobs at a time
                eta = (
                    f"ETA {_fmt_duration(rounds * sum(durations) / len(durations))} "
                    f"({left} run(s) left)"
                    if left
                    else "last run"
                )
                if result["status"] == "ok":
                    _say(
                        f"{prefix}: done in {_fmt_duration(took)} (train "
                        f"{_fmt_duration(result['train_wall_s'])}, {result['steps']} steps; eval "
                        f"{_fmt_duration(result['eval_wall_s'])}) | {_headline(result)} | {eta}"
                    )
                else:
                    _say(f"{prefix}: FAILED after {_fmt_duration(took)}: {result['error']} | {eta}")
                    if result.get("log_tail"):
                        _say(result["log_tail"])
            results.append(result)
            # Tables after every run: an interrupted sweep still leaves what it measured.
            write_outputs(
                _order(results, rows), settings, time.perf_counter() - sweep_start, data_prep_s
            )
    except BaseException:  # an interrupt or an error: no training goes on without the sweep
        pool.shutdown(wait=False, cancel_futures=True)
        _stop_running()
        raise
    pool.shutdown()
    total = time.perf_counter() - sweep_start
    failed = [_label(settings, r["row"], r.get("seed")) for r in results if r["status"] != "ok"]
    _say(
        f"sweep: {len(results) - len(failed)}/{len(results)} "
        f"{'runs' if len(settings.seeds) > 1 else 'rows'} finished in "
        f"{_fmt_duration(total)}"
        + (f"; FAILED: {', '.join(failed)}" if failed else "")
        + f"; wrote {_display(out / 'table.csv')}, {_display(out / 'table.png')}, "
        f"{_display(out / 'summary.md')}, {_display(out / 'study.json')}"
    )
    return _order(results, rows)


# ------------------------------------------------------------------------------------ output
def result_splits(results: Sequence[dict[str, Any]]) -> tuple[str, ...]:
    """The splits of a sweep's outputs: ``val`` and ``heldout``, and ``heldout_own`` when some
    run was evaluated on it (the other runs' lines for it are then empty)."""
    own = any(OWN_SPLIT in (r.get("splits") or {}) for r in results)
    return SPLITS + ((OWN_SPLIT,) if own else ())


def table_lines(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """``table.csv``'s lines: one per row x split (a failed row: one line per split, no numbers).

    Args:
        results: from :func:`run_sweep`.

    Returns:
        Dicts keyed by :data:`TABLE_COLUMNS`.
    """
    lines = []
    splits = result_splits(results)
    for result in results:
        for split in splits:
            metrics = result.get("splits", {}).get(split, {})
            line = {c: metrics.get(c) for c in TABLE_COLUMNS}
            line.update(
                row=result["row"],
                split=split,
                status="ok" if result["status"] == "ok" else f"failed: {result.get('error')}",
                train_wall_s=result.get("train_wall_s"),
                eval_wall_s=result.get("eval_wall_s"),
                steps=result.get("steps"),
                frame_agree30=result.get("frame_agree30"),
                same_as=result.get("same_as") or "",
                diffs=" ".join(result.get("diffs", [])),
            )
            lines.append(line)
    return lines


def _seeded_lines(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """:func:`table_lines` with each line's ``seed``."""
    lines = table_lines(results)
    splits = result_splits(results)
    repeated = [r for r in results for _ in splits]
    for line, result in zip(lines, repeated, strict=True):
        line["seed"] = result.get("seed")
    return lines


class SeedStats(NamedTuple):
    """One row x split over its seeds, per aggregated column (None where no seed has a value).

    Attributes:
        n: seeds that finished; only they enter the statistics.
        mean: the mean over those seeds.
        std: their sample standard deviation (n - 1 in the denominator); None below 2 seeds.
        worst: the worst value: the lowest accuracy or agreement, the highest median error,
            PnP failure rate or time (:data:`HIGHER_IS_BETTER`, :data:`LOWER_IS_BETTER`).
        worst_seed: the seed of that value (the first in seed order on a tie).
    """

    n: int
    mean: dict[str, float | None]
    std: dict[str, float | None]
    worst: dict[str, float | None]
    worst_seed: dict[str, int | None]


def aggregate(lines: Sequence[dict[str, Any]]) -> SeedStats:
    """The statistics of one row x split over its seeds.

    Args:
        lines: the :func:`table_lines` of one row and split, one per seed, each with its
            ``seed``; a line whose status is not ``ok`` is left out.

    Returns:
        :class:`SeedStats`; e.g. ``acc30`` 0.7, 0.6, 0.8 at seeds 0, 1, 2 give mean 0.7,
        std 0.1, worst 0.6 at seed 1.
    """
    finished = [line for line in lines if line["status"] == "ok"]
    mean: dict[str, float | None] = {}
    std: dict[str, float | None] = {}
    worst: dict[str, float | None] = {}
    worst_seed: dict[str, int | None] = {}
    for column in (*HIGHER_IS_BETTER, *LOWER_IS_BETTER):
        values = [
            (line["seed"], float(line[column]))
            for line in finished
            if line.get(column) is not None and math.isfinite(line[column])
        ]
        if not values:
            mean[column] = std[column] = worst[column] = worst_seed[column] = None
            continue
        numbers = [v for _, v in values]
        mean[column] = statistics.fmean(numbers)
        std[column] = statistics.stdev(numbers) if len(numbers) > 1 else None
        pick = min if column in HIGHER_IS_BETTER else max
        worst_seed[column], worst[column] = pick(values, key=lambda sv: sv[1])
    return SeedStats(len(finished), mean, std, worst, worst_seed)


def seed_table_lines(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """``table.csv``'s lines for a sweep at several seeds: per row x split, one line per seed
    (``stat`` = ``seed``), then its ``mean``, ``std`` and ``worst`` lines (:func:`aggregate`;
    ``n_seeds`` finished seeds; ``seed`` empty, since each column's worst may come from a
    different seed; the columns every seed shares, :data:`COMMON_COLUMNS`, as they are).

    Args:
        results: from :func:`run_sweep`, by row then seed.

    Returns:
        Dicts keyed by :data:`SEED_TABLE_COLUMNS`.
    """
    per_seed = _seeded_lines(results)
    for line in per_seed:
        line.update(stat="seed", n_seeds=None)
    lines: list[dict[str, Any]] = []
    for row in dict.fromkeys(r["row"] for r in results):
        for split in result_splits(results):
            group = [line for line in per_seed if line["row"] == row and line["split"] == split]
            lines += group
            stats = aggregate(group)
            failed = [str(line["seed"]) for line in group if line["status"] != "ok"]
            shared = next((line for line in group if line["status"] == "ok"), group[0])
            for stat in STATS:
                line = dict.fromkeys(SEED_TABLE_COLUMNS)
                line.update({c: shared[c] for c in COMMON_COLUMNS})
                line.update(getattr(stats, stat))
                line.update(
                    row=row,
                    split=split,
                    stat=stat,
                    n_seeds=stats.n,
                    status=f"failed at seed {', '.join(failed)}" if failed else "ok",
                )
                lines.append(line)
    return lines


def study_records(
    results: Sequence[dict[str, Any]], default_seed: int | None = None
) -> list[dict[str, Any]]:
    """``study.json``: one record per row x seed x split, keyed by :data:`STUDY_RECORD_KEYS`.

    Accuracies are fractions and ``median_deg`` degrees (the headline protocol: mapped,
    symmetry-aware); ``frame_agree30`` is the run's, the same on every split. The splits are
    :func:`result_splits`'s. A failed run's numbers are None (``null``).

    Args:
        results: from :func:`run_sweep`.
        default_seed: the seed of a run whose own is None (the base's ``seed_everything``).
    """
    records = []
    splits = result_splits(results)
    for result in results:
        ok = result["status"] == "ok"
        seed = result.get("seed")
        for split in splits:
            metrics = result.get("splits", {}).get(split, {}) if ok else {}
            records.append(
                {
                    "row": result["row"],
                    "seed": default_seed if seed is None else seed,
                    "split": split,
                    "acc30": metrics.get("acc30"),
                    "acc30_asymmetric": metrics.get("acc30_asymmetric"),
                    "median_deg": metrics.get("median_deg"),
                    "frame_agree30": result.get("frame_agree30") if ok else None,
                }
            )
    return records


def _cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if not math.isfinite(value) else f"{value:.4g}"
    return value


def _pct(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{100 * value:.1f}%"


def _write_table(
    path: Path, lines: Sequence[dict[str, Any]], columns: Sequence[str] = TABLE_COLUMNS
) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        writer.writerows([[_cell(line[c]) for c in columns] for line in lines])


PLOT_BARS = (
    ("val", "acc30", "held-out instances (val)", "tab:blue", None),
    ("val", "acc30_asymmetric", "val, asymmetric only", "tab:blue", "//"),
    ("heldout", "acc30", "held-out categories", "tab:orange", None),
    ("heldout", "acc30_asymmetric", "held-out cat., asymmetric only", "tab:orange", "//"),
)
OWN_PLOT_BARS = (
    (OWN_SPLIT, "acc30", "held-out cat., own mapping", "tab:green", None),
    (OWN_SPLIT, "acc30_asymmetric", "held-out cat., own mapping, asym.", "tab:green", "//"),
)


def _plot(path: Path, results: Sequence[dict[str, Any]], seeds: Sequence[int | None]) -> None:
    """Grouped Acc@30 bars per row; with several seeds the bar is the mean, the error bar the
    std and a cross the worst seed."""
    several_seeds = len(seeds) > 1
    # A bare Figure on the Agg canvas: no pyplot, no global backend switch.
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = list(dict.fromkeys(r["row"] for r in results))
    lines = _seeded_lines(results)
    x = np.arange(len(names))
    bars = PLOT_BARS + (OWN_PLOT_BARS if OWN_SPLIT in result_splits(results) else ())
    fig = Figure(figsize=(max(6.0, 1.1 * len(names) * len(bars) / 4 + 2), 4.0), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    width = 0.8 / len(bars)
    for j, (split, key, label, color, hatch) in enumerate(bars):
        stats = [
            aggregate([ln for ln in lines if ln["row"] == name and ln["split"] == split])
            for name in names
        ]
        heights = [s.mean[key] if s.mean[key] is not None else 0.0 for s in stats]
        errors = [s.std[key] or 0.0 for s in stats] if several_seeds else None
        positions = x + (j - (len(bars) - 1) / 2) * width
        ax.bar(
            positions,
            heights,
            width,
            yerr=errors,
            capsize=2 if several_seeds else 0,
            error_kw={"elinewidth": 0.8},
            label=label,
            color=color,
            alpha=1.0 if hatch else 0.45,
            hatch=hatch,
            edgecolor="black" if hatch else color,
            linewidth=1.2 if hatch else 0.0,
        )
        if several_seeds:
            worst = [(p, s.worst[key]) for p, s in zip(positions, stats, strict=True)]
            worst = [(p, w) for p, w in worst if w is not None]
            ax.plot(
                [p for p, _ in worst],
                [w for _, w in worst],
                linestyle="none",
                marker="x",
                markersize=5,
                markeredgewidth=1.2,
                color="crimson",
                label="worst seed" if j == 0 else None,
            )
    for i, name in enumerate(names):
        if all(r["status"] != "ok" for r in results if r["row"] == name):
            ax.text(i, 0.02, "failed", ha="center", va="bottom", rotation=90, color="red")
    ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("Acc@30 (symmetry-aware, mapped)")
    title = "Single-image pose per row on the synthetic world"
    if several_seeds:
        title += f"\nmean \u00b1 std over seeds {', '.join(str(s) for s in seeds)}; x: worst seed"
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)


def _base_value(settings: SweepSettings, *keys: str) -> Any:
    """A value of the stacked base and overrides, as written (no interpolation), or None."""
    merged: Any = _load_yaml(settings.base)
    for path in settings.overrides:
        merged = _merge(merged, _load_yaml(path))
    for key in keys:
        if not isinstance(merged, dict) or key not in merged:
            return None
        merged = merged[key]
    return merged


def _rows_wall(results: Sequence[dict[str, Any]]) -> float:
    """Training + evaluation seconds of the runs that ran (aliases not counted twice)."""
    return sum(
        (r.get("train_wall_s") or 0.0) + (r.get("eval_wall_s") or 0.0)
        for r in results
        if not r.get("same_as")
    )


def _deg(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} deg"


def _runs_md(results: Sequence[dict[str, Any]], with_seed: bool) -> list[str]:
    """The per-run Markdown table (with a seed column when the sweep has several)."""
    seed_head, seed_rule = ("seed | ", "---|") if with_seed else ("", "")
    own = OWN_SPLIT in result_splits(results)
    own_head, own_rule = ("held-out cat., own mapping | ", "---|") if own else ("", "")
    lines = [
        f"| row | {seed_head}val Acc@30 | val asym. | val median | val Acc@15 | val PnP fail | "
        f"held-out cat. Acc@30 | held-out median | {own_head}frame agreement | frame shared | "
        "train time | steps |",
        f"|---|{seed_rule}---|---|---|---|---|---|---|{own_rule}---|---|---|---|",
    ]
    for r in results:
        seed = f"{r.get('seed')} | " if with_seed else ""
        if r["status"] != "ok":
            empty = " |" * (10 + own)
            lines.append(f"| {r['row']} | {seed}failed: {r.get('error')} |{empty}")
            continue
        v, h = r["splits"]["val"], r["splits"]["heldout"]
        own_cell = f"{_pct(_metric(r, OWN_SPLIT, 'acc30'))} | " if own else ""
        name = r["row"] + (f" (= {r['same_as']})" if r.get("same_as") else "")
        lines.append(
            f"| {name} | {seed}{_pct(v['acc30'])} | {_pct(v['acc30_asymmetric'])} | "
            f"{_deg(v['median_deg'])} | {_pct(v['acc15'])} | {_pct(v['pnp_failure_rate'])} | "
            f"{_pct(h['acc30'])} | {_deg(h['median_deg'])} | {own_cell}"
            f"{_pct(r.get('frame_agree30'))} | "
            f"{_pct(v.get('frame_shared30'))} | {_fmt_duration(r['train_wall_s'] or 0)} | "
            f"{r.get('steps')} |"
        )
    return lines


def _stats_md(results: Sequence[dict[str, Any]]) -> list[str]:
    """The Markdown table of mean ± std and the worst seed per row (:func:`aggregate`)."""
    lines = _seeded_lines(results)

    def cell(stats: SeedStats, key: str, percent: bool) -> str:
        mean, std, worst = stats.mean[key], stats.std[key], stats.worst[key]
        if mean is None or worst is None:
            return "-"
        scale, unit = (100.0, "%") if percent else (1.0, " deg")
        spread = "" if std is None else f" \u00b1 {scale * std:.1f}"
        return (
            f"{scale * mean:.1f}{spread}{unit} "
            f"(worst {scale * worst:.1f}{unit}, seed {stats.worst_seed[key]})"
        )

    splits = result_splits(results)
    own = OWN_SPLIT in splits
    out = [
        "| row | seeds | val Acc@30 | val asym. | val median | held-out cat. Acc@30 | "
        f"held-out median | {'held-out cat., own mapping | ' if own else ''}frame agreement | "
        "frame shared | train time (mean) |",
        "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if own else ""),
    ]
    for row in dict.fromkeys(r["row"] for r in results):
        runs = [r for r in results if r["row"] == row]
        v, h, *o = (
            aggregate([ln for ln in lines if ln["row"] == row and ln["split"] == split])
            for split in splits
        )
        same_as = next((r["same_as"] for r in runs if r.get("same_as")), None)
        name = row + (f" (= {same_as})" if same_as else "")
        if v.n == 0:
            out.append(f"| {name} | 0/{len(runs)} | failed |" + "  |" * (7 + own))
            continue
        cells = [
            f"{v.n}/{len(runs)}",
            cell(v, "acc30", True),
            cell(v, "acc30_asymmetric", True),
            cell(v, "median_deg", False),
            cell(h, "acc30", True),
            cell(h, "median_deg", False),
            *([cell(o[0], "acc30", True)] if o else []),
            cell(v, "frame_agree30", True),
            cell(v, "frame_shared30", True),
            _fmt_duration(v.mean["train_wall_s"] or 0),
        ]
        out.append(f"| {name} | {' | '.join(cells)} |")
    return out


def _summary_md(
    results: Sequence[dict[str, Any]], settings: SweepSettings, total_s: float, data_prep_s: float
) -> str:
    steps = {r.get("steps") for r in results if r.get("steps") is not None}
    budget = settings.max_steps or _base_value(settings, "trainer", "max_steps")
    several = len(settings.seeds) > 1
    if several:
        seeds = "seeds = " + ", ".join(str(s) for s in settings.seeds)
    else:
        seed = settings.seeds[0]
        seeds = f"seed = {seed if seed is not None else _base_value(settings, 'seed_everything')}"
    head = [
        f"# Study results: {settings.base.name}",
        "",
        f"Base `{_display(settings.base)}`"
        + "".join(f" + `{_display(p)}`" for p in settings.overrides)
        + f"; budget max_steps = {budget}"
        + f" (steps run: {', '.join(str(s) for s in sorted(steps)) or '-'}); "
        + f"{seeds}.",
        f"Evaluation: last checkpoint, up to {settings.eval_limit or 'all'} groups per split "
        f"(all views), convention mapping fitted on up to {settings.mapping_limit or 'all'} "
        "training groups; symmetry-aware error of the mapped predictions.",
        f"Wall time of this invocation: {_fmt_duration(total_s)} in all, data preparation "
        f"{_fmt_duration(data_prep_s)}; the rows' own training + evaluation: "
        f"{_fmt_duration(_rows_wall(results))} (kept across --resume).",
        "",
    ]
    if several:
        head += [
            "Over the seeds that finished: mean \u00b1 sample standard deviation, and the worst "
            "seed (the lowest accuracy or agreement, the highest median error).",
            "",
            *_stats_md(results),
            "",
            "Per seed:",
            "",
        ]
    tail = ["", "![Acc@30 per row](table.png)", ""]
    return "\n".join(head + _runs_md(results, several) + tail)


# ------------------------------------------------------------- data scale and per category
def _seed_of(result: dict[str, Any], default_seed: int | None) -> int | None:
    seed = result.get("seed")
    return default_seed if seed is None else seed


def _metric(result: dict[str, Any], split: str, key: str, category: str | None = None) -> Any:
    metrics = result.get("splits", {}).get(split) or {}
    if category is not None:
        metrics = (metrics.get("per_category") or {}).get(category) or {}
    return metrics.get(key)


def scale_lines(
    results: Sequence[dict[str, Any]], default_seed: int | None = None
) -> list[dict[str, Any]]:
    """``scale.csv``: held-out-category accuracy against the number of training categories.

    One line per finished run whose training categories are known (:func:`training_categories`),
    by number of categories, then row and seed: ``n_categories``, the ``heldout`` split's
    Acc@30 (all and asymmetric) and median, the ``heldout_own`` split's Acc@30 (all and
    asymmetric; None where the run has no such split), the ``val`` split's Acc@30 (held-out
    instances of the run's own training categories), the frame agreement and the categories.

    Args:
        results: from :func:`run_sweep`.
        default_seed: the seed of a run whose own is None.
    """
    lines = []
    for result in results:
        categories = result.get("train_categories")
        if result["status"] != "ok" or not categories:
            continue
        lines.append(
            {
                "row": result["row"],
                "seed": _seed_of(result, default_seed),
                "n_categories": len(categories),
                "heldout_acc30": _metric(result, "heldout", "acc30"),
                "heldout_acc30_asymmetric": _metric(result, "heldout", "acc30_asymmetric"),
                "heldout_median_deg": _metric(result, "heldout", "median_deg"),
                "heldout_own_acc30": _metric(result, OWN_SPLIT, "acc30"),
                "heldout_own_acc30_asymmetric": _metric(result, OWN_SPLIT, "acc30_asymmetric"),
                "val_acc30": _metric(result, "val", "acc30"),
                "frame_agree30": result.get("frame_agree30"),
                "frame_shared30": _metric(result, "val", "frame_shared30"),
                "categories": " ".join(categories),
            }
        )
    return sorted(lines, key=lambda line: line["n_categories"])  # stable: rows, seeds in order


def control_lines(
    results: Sequence[dict[str, Any]], default_seed: int | None = None
) -> list[dict[str, Any]]:
    """``control.csv``: each per-category model (a run trained on one category ``c``, Ours^cat)
    against the category-agnostic model on that category.

    The agnostic model is the finished run at the same seed trained on the most categories,
    ``c`` among them (the first such row on a tie). Both are scored on the ``val`` images of
    ``c`` (held-out instances, each with its own per-category mapping): Acc@30 and median;
    ``difference`` = agnostic - per-category Acc@30. The per-category model's and the agnostic
    model's held-out-category Acc@30 are given beside.

    Args:
        results: from :func:`run_sweep`.
        default_seed: the seed of a run whose own is None.
    """
    finished = [r for r in results if r["status"] == "ok" and r.get("train_categories")]
    lines = []
    for single in (r for r in finished if len(r["train_categories"]) == 1):
        category = single["train_categories"][0]
        seed = _seed_of(single, default_seed)
        wider = [
            r
            for r in finished
            if _seed_of(r, default_seed) == seed
            and category in r["train_categories"]
            and len(r["train_categories"]) > 1
        ]
        agnostic = max(wider, key=lambda r: len(r["train_categories"]), default=None)
        own = _metric(single, "val", "acc30", category)
        other = None if agnostic is None else _metric(agnostic, "val", "acc30", category)
        lines.append(
            {
                "category": category,
                "seed": seed,
                "single_row": single["row"],
                "single_acc30": own,
                "single_median_deg": _metric(single, "val", "median_deg", category),
                "agnostic_row": None if agnostic is None else agnostic["row"],
                "agnostic_n_categories": None
                if agnostic is None
                else len(agnostic["train_categories"]),
                "agnostic_acc30": other,
                "agnostic_median_deg": None
                if agnostic is None
                else _metric(agnostic, "val", "median_deg", category),
                "difference": None if own is None or other is None else other - own,
                "single_heldout_acc30": _metric(single, "heldout", "acc30"),
                "agnostic_heldout_acc30": None
                if agnostic is None
                else _metric(agnostic, "heldout", "acc30"),
                "single_heldout_own_acc30": _metric(single, OWN_SPLIT, "acc30"),
                "agnostic_heldout_own_acc30": None
                if agnostic is None
                else _metric(agnostic, OWN_SPLIT, "acc30"),
            }
        )
    return lines


def _plot_scale(path: Path, lines: Sequence[dict[str, Any]]) -> None:
    """Held-out-category Acc@30 against the number of training categories, one dot per run and
    the mean over seeds joined by a line."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0, 3.6), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for key, label, color in (
        ("heldout_acc30", "held-out categories", "tab:orange"),
        ("heldout_acc30_asymmetric", "held-out cat., asymmetric only", "tab:red"),
        ("heldout_own_acc30", "held-out cat., own mapping", "tab:green"),
        ("val_acc30", "held-out instances (val)", "tab:blue"),
    ):
        points = [(ln["n_categories"], ln[key]) for ln in lines if ln[key] is not None]
        if not points:
            continue
        ax.plot(*zip(*points, strict=True), linestyle="none", marker="o", alpha=0.4, color=color)
        ns = sorted({n for n, _ in points})
        means = [statistics.fmean(v for m, v in points if m == n) for n in ns]
        ax.plot(ns, means, marker="o", color=color, label=label)
    # A linear axis: on a log axis neighbouring counts such as 20 and 22 share one label's width.
    ticks = sorted({ln["n_categories"] for ln in lines})
    ax.set_xticks(ticks, [str(t) for t in ticks], fontsize=8)
    ax.set_xlim(0, max(ticks) * 1.05)
    ax.set_ylim(0, 1)
    ax.set_xlabel("training categories")
    ax.set_ylabel("Acc@30 (symmetry-aware, mapped)")
    ax.set_title("Data scale: one step budget, more categories", fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)


def _scale_md(scale: Sequence[dict[str, Any]], control: Sequence[dict[str, Any]]) -> list[str]:
    """The summary's data-scale and per-category sections (empty when there is nothing)."""
    out: list[str] = []
    own = any(ln["heldout_own_acc30"] is not None for ln in scale)
    if len({ln["n_categories"] for ln in scale}) > 1:
        out += [
            "",
            "## Data scale",
            "",
            "Held-out-category Acc@30 against the number of training categories (mean over "
            "the seeds that finished; `val` is held-out instances of each run's own "
            "categories).",
            "",
            "| row | training categories | runs | held-out cat. Acc@30 | held-out asym. | "
            + ("own mapping | own mapping, asym. | " if own else "")
            + "val Acc@30 | frame agreement | frame shared |",
            "|---|---|---|---|---|---|---|---|" + ("---|---|" if own else ""),
        ]
        for row in dict.fromkeys(ln["row"] for ln in scale):
            group = [ln for ln in scale if ln["row"] == row]

            def mean(key: str, group: list[dict[str, Any]] = group) -> float | None:
                values = [ln[key] for ln in group if ln[key] is not None]
                return statistics.fmean(values) if values else None

            out.append(
                f"| {row} | {group[0]['n_categories']} | {len(group)} | "
                f"{_pct(mean('heldout_acc30'))} | {_pct(mean('heldout_acc30_asymmetric'))} | "
                + (
                    f"{_pct(mean('heldout_own_acc30'))} | "
                    f"{_pct(mean('heldout_own_acc30_asymmetric'))} | "
                    if own
                    else ""
                )
                + f"{_pct(mean('val_acc30'))} | {_pct(mean('frame_agree30'))} | "
                f"{_pct(mean('frame_shared30'))} |"
            )
        out += ["", "![held-out accuracy against training categories](scale.png)"]
    if control:
        out += [
            "",
            "## Per-category control",
            "",
            "Each per-category model (Ours^cat, trained on that category alone, same budget) "
            "against the category-agnostic model on the same category's `val` images.",
            "",
            "| category | seed | per-category Acc@30 | agnostic Acc@30 | agnostic - per-category | "
            "per-category median | agnostic median | held-out cat. Acc@30 (per-cat. / agnostic) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for ln in control:
            diff = ln["difference"]
            out.append(
                f"| {ln['category']} | {ln['seed']} | {_pct(ln['single_acc30'])} | "
                f"{_pct(ln['agnostic_acc30'])} ({ln['agnostic_row'] or '-'}) | "
                f"{'-' if diff is None else f'{100 * diff:+.1f} points'} | "
                f"{_deg(ln['single_median_deg'])} | {_deg(ln['agnostic_median_deg'])} | "
                f"{_pct(ln['single_heldout_acc30'])} / {_pct(ln['agnostic_heldout_acc30'])} |"
            )
    return out


SCALE_COLUMNS = (
    "row",
    "seed",
    "n_categories",
    "heldout_acc30",
    "heldout_acc30_asymmetric",
    "heldout_median_deg",
    "heldout_own_acc30",
    "heldout_own_acc30_asymmetric",
    "val_acc30",
    "frame_agree30",
    "frame_shared30",
    "categories",
)
CONTROL_COLUMNS = (
    "category",
    "seed",
    "single_row",
    "single_acc30",
    "single_median_deg",
    "agnostic_row",
    "agnostic_n_categories",
    "agnostic_acc30",
    "agnostic_median_deg",
    "difference",
    "single_heldout_acc30",
    "agnostic_heldout_acc30",
    "single_heldout_own_acc30",
    "agnostic_heldout_own_acc30",
)


def write_outputs(
    results: Sequence[dict[str, Any]], settings: SweepSettings, total_s: float, data_prep_s: float
) -> None:
    """Write ``table.csv``, ``table.png``, ``summary.md``, ``study.json`` and ``sweep.json``
    into ``OUT``; with runs of different numbers of training categories also ``scale.csv`` and
    ``scale.png``, and with per-category runs ``control.csv``."""
    out = settings.out
    several = len(settings.seeds) > 1
    if several:
        _write_table(out / "table.csv", seed_table_lines(results), SEED_TABLE_COLUMNS)
    else:
        _write_table(out / "table.csv", table_lines(results))
    _plot(out / "table.png", results, settings.seeds)
    default_seed = _base_value(settings, "seed_everything")
    scale, control = scale_lines(results, default_seed), control_lines(results, default_seed)
    if len({ln["n_categories"] for ln in scale}) > 1:
        _write_table(out / "scale.csv", scale, SCALE_COLUMNS)
        _plot_scale(out / "scale.png", scale)
    if control:
        _write_table(out / "control.csv", control, CONTROL_COLUMNS)
    summary = _summary_md(results, settings, total_s, data_prep_s)
    (out / "summary.md").write_text(
        "\n".join([summary.rstrip("\n"), *_scale_md(scale, control), ""])
    )
    _write_json(out / "study.json", study_records(results, default_seed))
    _write_json(
        out / "sweep.json",
        {
            "base": _display(settings.base),
            "overrides": [_display(p) for p in settings.overrides],
            "max_steps": settings.max_steps,
            "seed": None if several else settings.seeds[0],
            "seeds": list(settings.seeds),
            "eval_limit": settings.eval_limit,
            "mapping_limit": settings.mapping_limit,
            "total_wall_s": total_s,
            "data_prep_s": data_prep_s,
            "rows": [
                {k: r.get(k) for k in ("row", "seed", "status", "error", "same_as", "command")}
                for r in results
            ],
        },
    )


# --------------------------------------------------------------------------------------- CLI
def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


MAX_SEED = 2**32 - 1  # the range seed_everything accepts


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: a comma list of distinct seeds, e.g. ``"0,1,2"`` -> ``(0, 1, 2)``.

    Raises:
        argparse.ArgumentTypeError: an empty list or item, a non-integer, a seed outside
            ``0 .. 2**32 - 1``, a repeated seed.
    """
    items = [item.strip() for item in text.split(",")]
    if not any(items):
        raise argparse.ArgumentTypeError("expected a comma list of seeds, e.g. 0,1,2")
    seeds: list[int] = []
    for item in items:
        if not item:
            raise argparse.ArgumentTypeError(f"empty item in {text!r}")
        try:
            seed = int(item)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{item!r} is not an integer seed") from None
        if not 0 <= seed <= MAX_SEED:
            raise argparse.ArgumentTypeError(f"seed {seed} is outside 0..{MAX_SEED}")
        if seed in seeds:
            raise argparse.ArgumentTypeError(f"seed {seed} is given twice")
        seeds.append(seed)
    return tuple(seeds)


def _parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="python -m lightning_canon.sweep",
        description=(
            "Train every ablation row under one budget at one or more seeds, evaluate each "
            "run on held-out instances and held-out categories, and write table.csv, "
            "table.png, summary.md, study.json."
        ),
        epilog="Exit codes: 0 every row finished, 1 a row failed, 2 bad arguments.",
    )
    parser.add_argument("--base", required=True, type=Path, help="full base config")
    parser.add_argument("--grid", required=True, type=Path, help="folder of ablation diffs")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument(
        "--mesh-dir",
        type=Path,
        default=None,
        help="folder of mesh-size diffs (default: the folder named after --base, if any)",
    )
    parser.add_argument("--rows", default=None, help="comma list of rows to run (default: all)")
    parser.add_argument("--max-steps", type=_positive, default=None, help="training budget")
    seed = parser.add_mutually_exclusive_group()
    seed.add_argument("--seed", type=int, default=None, help="seed_everything for every row")
    seed.add_argument(
        "--seeds",
        type=parse_seeds,
        default=None,
        help="comma list of seeds, every row run at each (e.g. 0,1,2); run folders "
        "OUT/<row>/seed<S> when more than one",
    )
    parser.add_argument(
        "--override",
        action="append",
        type=Path,
        default=[],
        help="config stacked after --base and before each row's diff (repeatable)",
    )
    parser.add_argument(
        "--eval-limit", type=_positive, default=160, help="evaluation groups per split (160)"
    )
    parser.add_argument(
        "--mapping-limit",
        type=_positive,
        default=160,
        help="training groups for the convention mapping (160)",
    )
    parser.add_argument(
        "--row-timeout", type=float, default=None, help="stop a row's training after N seconds"
    )
    parser.add_argument(
        "--jobs",
        type=_positive,
        default=1,
        help="training runs at once (1); each takes the cores one training uses, and the "
        "evaluations run one at a time",
    )
    parser.add_argument("--dry-run", action="store_true", help="list rows and commands only")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="skip runs (row, seed) already finished with the same command",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (module docstring)."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    select = [s.strip() for s in args.rows.split(",") if s.strip()] if args.rows else None
    try:
        for path in args.override:
            if not path.is_file():
                raise SweepError(f"--override {path}: no such config file")
        rows = plan_rows(args.base, args.grid, args.mesh_dir, args.override, select)
    except SweepError as exn:
        print(f"error: {exn}", file=sys.stderr)
        return EXIT_BAD_INPUT
    settings = SweepSettings(
        base=args.base,
        out=args.out,
        overrides=tuple(args.override),
        max_steps=args.max_steps,
        seeds=args.seeds or (args.seed,),
        eval_limit=args.eval_limit,
        mapping_limit=args.mapping_limit,
        row_timeout=args.row_timeout,
        jobs=args.jobs,
    )
    if args.dry_run:
        seeds = settings.seeds
        runs = [(row, seed) for seed in seeds for row in rows]
        trainings = sum(row.same_as is None for row, _ in runs)
        at = f" at {len(seeds)} seeds" if len(seeds) > 1 else ""
        _say(f"{len(rows)} rows{at}, {trainings} training run(s):")
        for i, (row, seed) in enumerate(runs, start=1):
            prefix = f"[{i}/{len(runs)}] {_label(settings, row.name, seed)}"
            if row.same_as is not None:
                _say(f"{prefix}: reuses {row.same_as} (its diff changes nothing)")
            else:
                _say(f"{prefix}: {shlex.join(row_command(row, settings, seed))}")
        _say(
            f"then each run's last checkpoint is evaluated on {', '.join(SPLITS)} (up to "
            f"{settings.eval_limit} groups) with the mapping from up to {settings.mapping_limit} "
            f"training groups; outputs in {_display(settings.out)}"
        )
        return EXIT_OK
    try:
        results = run_sweep(rows, settings, resume=args.resume)
    except SweepError as exn:
        print(f"error: {exn}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("error: interrupted; rerun with --resume to continue", file=sys.stderr)
        return 130
    return EXIT_OK if all(r["status"] == "ok" for r in results) else EXIT_FAILED_ROW


if __name__ == "__main__":
    # As train.py: OpenMP threads that spin while waiting stall on shared cores; set before
    # torch loads (the evaluation runs in this process). An explicit setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    sys.exit(main())
