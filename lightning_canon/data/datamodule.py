"""LightningDataModule over sequence-group shards (training, validation, evaluation loaders).

Training batches: ``groups_per_batch`` groups of ``views_per_group`` stratified views, cropped
and augmented in the dataloader workers, no ground truth (``gt.json`` is never decoded). Evaluation
batches: all stored views of each group (or ``views`` stratified ones), deterministic crops with
``crop_padding``, no augmentation, plus ``R_cam_obj`` and ``symmetry`` from ``gt.json``.

Validation reads up to three named sets (:attr:`SequenceGroupDataModule.val_loader_names`):
``mapping`` (labelled samples that fit the per-category convention mapping), ``val`` (labelled
samples scored after mapping: ``val/acc30``) and ``frames`` (multi-view sequences read *without*
ground truth, e.g. uCO3D, for the label-free view agreement). Each is optional. ``setup``
refuses a ``val``, ``mapping`` or ``heldout`` set whose first sample has no ``gt.json`` (read
with ground truth, every sample would be skipped): such shards belong in ``frames``.

Two values cross into the workers through shared memory created in ``__init__`` (so before any
worker starts): the global step (:meth:`SequenceGroupDataModule.set_global_step`, read by the
geometric-augmentation schedule) and the count of skipped corrupt samples
(:attr:`SequenceGroupDataModule.skipped`, for logging as ``data/skipped``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tarfile
from pathlib import Path
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch.utils.data import DataLoader

from lightning_canon.data import schema, storage
from lightning_canon.data.augment import (
    GeometricAugmentation,
    PhotometricAugmentation,
    SharedStep,
    sample_crop_params,
)
from lightning_canon.data.crops import crop_group, deterministic_params, stratified_view_indices
from lightning_canon.data.loader import PrefetchingDataLoader
from lightning_canon.data.manifest import ManifestError, check_shards
from lightning_canon.data.pipeline import (
    Example,
    GroupStream,
    SkipCounter,
    StageError,
    check_shard_stages,
    expand_shards,
    single_threaded_opencv,
)

#: ``train_sampling`` choices: shards with replacement, or in passes without
TRAIN_SAMPLING = frozenset({"resampled", "passes"})

__all__ = [
    "EvalTransform",
    "PhotometricBatchTransform",
    "SequenceGroupDataModule",
    "TrainTransform",
    "category_shards",
]


class TrainTransform:
    """Group -> training example: stratified views, crops, geometric aug once the step allows.

    Args:
        views_per_group: K.
        crop_size: S.
        crop_padding: padding fraction while geometric augmentation is off.
        num_points: P.
        step: shared global step; geometric augmentation runs when ``step >= start_step``.
        start_step: first step with geometric augmentation.
        geometric: its probabilities and ranges.
        pca_alignment: False undoes ``meta.R_seq_src`` (no-PCA ablation).
    """

    def __init__(
        self,
        views_per_group: int,
        crop_size: int,
        crop_padding: float,
        num_points: int,
        step: SharedStep,
        start_step: int,
        geometric: GeometricAugmentation | None = None,
        pca_alignment: bool = True,
    ) -> None:
        self.views_per_group = views_per_group
        self.crop_size = crop_size
        self.crop_padding = crop_padding
        self.num_points = num_points
        self.step = step
        self.start_step = start_step
        self.geometric = geometric if geometric is not None else GeometricAugmentation()
        self.pca_alignment = pca_alignment

    def __call__(self, group: schema.SequenceGroup, rng: np.random.Generator) -> Example:
        geometric = self.geometric if self.step.get() >= self.start_step else None
        params = sample_crop_params(
            rng,
            group.meta.frame_index,
            self.views_per_group,
            self.crop_size,
            padding=self.crop_padding,
            geometric=geometric,
        )
        return crop_group(
            group,
            params,
            self.crop_size,
            self.num_points,
            pca_alignment=self.pca_alignment,
            rng=rng,
        )


class StratifiedViews:
    """View selector run before decoding: ``k`` views, one per temporal stratum, jittered."""

    def __init__(self, k: int) -> None:
        self.k = k

    def __call__(self, meta: schema.SequenceMeta, rng: np.random.Generator) -> np.ndarray:
        return stratified_view_indices(meta.frame_index, self.k, rng)


class EvalTransform:
    """Group -> evaluation example: deterministic views and crops, ground truth when decoded."""

    def __init__(
        self,
        crop_size: int,
        crop_padding: float,
        num_points: int,
        views: str | int = "all",
        with_ground_truth: bool = True,
        pca_alignment: bool = True,
    ) -> None:
        if views != "all" and not (isinstance(views, int) and views > 0):
            raise ValueError(f"views must be 'all' or a positive int, got {views!r}")
        self.crop_size = crop_size
        self.crop_padding = crop_padding
        self.num_points = num_points
        self.views = views
        self.with_ground_truth = with_ground_truth
        self.pca_alignment = pca_alignment

    def __call__(self, group: schema.SequenceGroup, rng: np.random.Generator) -> Example:
        params = deterministic_params(group, self.views, self.crop_padding)
        return crop_group(
            group,
            params,
            self.crop_size,
            self.num_points,
            pca_alignment=self.pca_alignment,
            with_ground_truth=self.with_ground_truth,
        )


class PhotometricBatchTransform:
    """Photometric augmentation of a collated batch's images, all B*K views in one call."""

    def __init__(self, augmentation: PhotometricAugmentation | None = None) -> None:
        self.augmentation = augmentation if augmentation is not None else PhotometricAugmentation()

    def __call__(self, batch: Example, rng: np.random.Generator) -> Example:
        batch[schema.BATCH_IMAGE] = self.augmentation(
            batch[schema.BATCH_IMAGE], seed=int(rng.integers(2**62))
        )
        return batch


class SequenceGroupDataModule(L.LightningDataModule):
    """Sequence-group shards -> training and evaluation loaders.

    Args:
        train_shards: training shards: brace pattern, glob, or comma-separated list.
        val_shards: validation shards (evaluation batches with ground truth), or None.
        mapping_shards: training-split shards read *with* ground truth, to fit the convention
            mapping during validation, or None.
        frames_shards: multi-view sequence shards read *without* ground truth (unlabelled
            sequences such as uCO3D's val subset), for the label-free view agreement during
            validation, or None.
        heldout_shards: held-out shards for ``test``, or None.
        heldout_mapping_shards: shards of the held-out categories, disjoint from
            ``heldout_shards``, read with ground truth to fit each held-out category's own
            convention mapping (the paper's protocol: every benchmark category is mapped on its
            own training split, whether the model trained on it or not); read only by the
            evaluation (``lightning_canon.sweep``'s ``heldout_own`` split), or None.
        views_per_group: K, views per training group.
        groups_per_batch: B, groups per batch (training and evaluation).
        crop_size: crop side S in pixels.
        crop_padding: mask-box padding fraction (training before geometric aug, and evaluation).
        num_points: P, points per group.
        num_workers: dataloader workers per loader.
        shuffle_buffer: raw samples in each training worker's shuffle buffer.
        epoch_groups: groups per training epoch over all ranks (the stream is infinite).
        train_sampling: how the training stream draws shards: ``"resampled"``, with replacement
            per reader; ``"passes"``, without replacement, every shard once per pass over all
            ranks and workers (:mod:`lightning_canon.data.pipeline`).
        geometric_aug_start_step: global step from which geometric augmentation runs.
        photometric_aug: colour jitter, grayscale and blur on training crops.
        pca_alignment: keep the PCA-aligned sequence frame; False undoes ``meta.R_seq_src`` on
            cameras and points (the no-PCA ablation).
        max_eval_groups: read at most this many groups per evaluation loader (the first ones), or
            all.
        max_frames_groups: the same for the frames set; None: ``max_eval_groups``.
        seed: seed of the data streams and augmentation.
        synthetic: keyword arguments of ``data_prep.synthetic.generate_dataset``; when set and
            ``train_shards`` matches nothing, ``prepare_data`` generates the synthetic dataset.
        train_categories: train on these categories only: of ``train_shards``, ``val_shards``
            and ``mapping_shards`` keep the shards of these categories (:func:`category_shards`;
            the shards must be written one category per shard, ``data_prep.synthetic
            --shard-by-category``); ``heldout_shards`` and ``frames_shards`` are kept whole.
            None: every category.
        category_schedule: a curriculum over the training categories, ``[[start_step,
            categories], ...]``: from training step ``start_step`` on, the training stream draws
            only the shards of ``categories``: a list of names, a number n (the first n
            training categories: ``train_categories`` in its order, else the categories in the
            order of their first shard in ``train_shards``; all of them when there are at most
            n), or None (every training category). The first stage starts at step 0 and the
            steps increase. The shards must be written one category per shard, as for
            ``train_categories``, and every category named must be a training category.
            Validation, the convention mapping and the frame check see every training category
            throughout. None: every training category from the first step.

    The arguments are saved (``save_hyperparameters``) as plain data (paths as strings), so
    every checkpoint holds them as ``datamodule_hyper_parameters`` and still loads with
    ``torch.load(weights_only=True)``: inference takes its crop size and padding from there.
    """

    def __init__(
        self,
        train_shards: str,
        val_shards: str | None = None,
        mapping_shards: str | None = None,
        heldout_shards: str | None = None,
        heldout_mapping_shards: str | None = None,
        frames_shards: str | None = None,
        views_per_group: int = 4,
        groups_per_batch: int = 8,
        crop_size: int = 64,
        crop_padding: float = 0.1,
        num_points: int = 256,
        num_workers: int = 2,
        shuffle_buffer: int = 256,
        epoch_groups: int = 2048,
        train_sampling: Literal["resampled", "passes"] = "resampled",
        geometric_aug_start_step: int = 7500,
        photometric_aug: bool = True,
        pca_alignment: bool = True,
        max_eval_groups: int | None = None,
        max_frames_groups: int | None = None,
        seed: int = 0,
        synthetic: dict[str, Any] | None = None,
        train_categories: list[str] | None = None,
        category_schedule: list[tuple[int, list[str] | int | None]] | None = None,
    ) -> None:
        super().__init__()
        for name, value in [
            ("views_per_group", views_per_group),
            ("groups_per_batch", groups_per_batch),
            ("crop_size", crop_size),
            ("num_points", num_points),
            ("epoch_groups", epoch_groups),
        ]:
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        if train_categories is not None and not train_categories:
            raise ValueError("train_categories must name at least one category (or be None)")
        if train_sampling not in TRAIN_SAMPLING:
            raise ValueError(
                f"train_sampling must be one of {sorted(TRAIN_SAMPLING)}, got {train_sampling!r}"
            )
        # The checkpoint is the record: Lightning stores these arguments in every checkpoint as
        # ``datamodule_hyper_parameters``, where inference reads the crop size and padding.
        self.save_hyperparameters()
        _make_plain(self.hparams)
        self.train_shards = train_shards
        self.val_shards = val_shards
        self.mapping_shards = mapping_shards
        self.heldout_shards = heldout_shards
        self.heldout_mapping_shards = heldout_mapping_shards
        self.frames_shards = frames_shards
        self.views_per_group = views_per_group
        self.groups_per_batch = groups_per_batch
        self.crop_size = crop_size
        self.crop_padding = crop_padding
        self.num_points = num_points
        self.num_workers = num_workers
        self.shuffle_buffer = shuffle_buffer
        self.epoch_groups = epoch_groups
        self.train_sampling = train_sampling
        self.geometric_aug_start_step = geometric_aug_start_step
        self.photometric_aug = photometric_aug
        self.pca_alignment = pca_alignment
        self.max_eval_groups = max_eval_groups
        self.max_frames_groups = max_frames_groups
        self.seed = seed
        self.synthetic = synthetic
        self.train_categories = None if train_categories is None else list(train_categories)
        self.category_schedule = (
            None
            if category_schedule is None
            else [
                (int(start), names if names is None or isinstance(names, int) else list(names))
                for start, names in category_schedule
            ]
        )
        if self.category_schedule is not None:
            check_category_schedule(self.category_schedule)
            if train_sampling != "resampled":
                raise StageError('category_schedule needs train_sampling: "resampled"')
        # Shared with the workers; must exist before any DataLoader starts its workers.
        self._global_step = SharedStep(0)
        self._skip_counter = SkipCounter()
        self._shards: dict[str, list[str]] = {}

    # -- shared state ----------------------------------------------------------------------------

    def set_global_step(self, step: int) -> None:
        """Publish the trainer's global step to the augmentation running in the workers."""
        self._global_step.set(step)

    @property
    def global_step(self) -> int:
        return self._global_step.get()

    @property
    def skipped(self) -> int:
        """Samples skipped as corrupt so far, summed over all workers of all loaders (this rank)."""
        return self._skip_counter.value

    @property
    def skip_counter(self) -> SkipCounter:
        """The shared count behind :attr:`skipped`, with its split by kind."""
        return self._skip_counter

    def state_dict(self) -> dict[str, Any]:
        return {"global_step": self.global_step}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.set_global_step(int(state_dict.get("global_step", 0)))

    # -- set-up ----------------------------------------------------------------------------------

    def prepare_data(self) -> None:
        """Generate the synthetic dataset when configured and missing or incomplete.

        Incomplete means: the training shards are missing, or the generator's ``manifest.json``
        (written last) is, as after a generation that was interrupted, or it disagrees with the
        shards (:func:`~lightning_canon.data.manifest.check_shards`). A manifest written with
        other generator arguments (an older config) also regenerates, so that a run never
        trains on a world its config does not describe.
        """
        if self.synthetic is None:
            return
        out_dir = self.synthetic.get("out_dir")
        manifest = Path(out_dir) / "manifest.json" if out_dir is not None else None
        complete = manifest is not None and manifest.is_file()
        try:
            check_shards(expand_shards(self.train_shards, check_manifest=False))
        except (FileNotFoundError, ManifestError):
            complete = False
        if complete and not _same_generation(self.synthetic, manifest):
            rank_zero_warn(f"{out_dir} was generated with other arguments: regenerating it")
            complete = False
        if not complete:
            from lightning_canon.data.synthetic import generate_dataset  # the demo path only

            generate_dataset(**self.synthetic)

    def setup(self, stage: str | None = None) -> None:
        """Resolve the shard patterns the stage needs; a missing or empty one is an error here."""
        wanted = {
            "fit": ["train", "val", "mapping", "frames"],
            "validate": ["val", "mapping", "frames"],
            "test": ["heldout"],
            "predict": ["heldout"],
        }.get(stage or "", ["train", "val", "mapping", "frames", "heldout"])
        patterns = {
            "train": self.train_shards,
            "val": self.val_shards,
            "mapping": self.mapping_shards,
            "frames": self.frames_shards,
            "heldout": self.heldout_shards,
        }
        for name in wanted:
            if patterns[name] is not None and name not in self._shards:
                try:
                    self._shards[name] = expand_shards(patterns[name])
                except FileNotFoundError as exn:
                    raise FileNotFoundError(f"{name}_shards: {exn}") from exn
                if self.train_categories is not None and name in _CATEGORY_SETS:
                    # A small val split may miss a category; training and mapping may not.
                    self._shards[name] = category_shards(
                        self._shards[name], self.train_categories, f"{name}_shards", name != "val"
                    )
                if name in ("val", "mapping", "heldout"):
                    _check_labelled(name, self._shards[name][0])

    def _resolved(self, name: str) -> list[str]:
        if name not in self._shards:
            self.setup(None if name == "heldout" else "fit")
        if name not in self._shards:
            raise ValueError(f"{name}_shards is not configured")
        return self._shards[name]

    # -- loaders ---------------------------------------------------------------------------------

    def _world_size(self) -> int:
        trainer = getattr(self, "trainer", None)
        return int(trainer.world_size) if trainer is not None else 1

    def _ranks(self) -> dict[str, int]:
        """The trainer's (rank, world size) for the streams, read in the main process: a worker
        started by spawn or forkserver cannot see ``torch.distributed``."""
        trainer = getattr(self, "trainer", None)
        if trainer is None:
            return {}
        return {"rank": int(trainer.global_rank), "world_size": int(trainer.world_size)}

    def train_dataloader(self) -> DataLoader:
        """Infinite resampled stream cut into epochs of ``epoch_groups`` groups (over all ranks)."""
        readers = max(1, self.num_workers)
        batches_per_rank = math.ceil(
            self.epoch_groups / (self.groups_per_batch * self._world_size())
        )
        transform = TrainTransform(
            self.views_per_group,
            self.crop_size,
            self.crop_padding,
            self.num_points,
            self._global_step,
            self.geometric_aug_start_step,
            pca_alignment=self.pca_alignment,
        )
        stream = GroupStream(
            self._resolved("train"),
            transform,
            self.groups_per_batch,
            resampled=True,
            replacement=self.train_sampling == "resampled",
            epoch_batches=math.ceil(batches_per_rank / readers),
            num_workers=self.num_workers,
            shuffle_buffer=self.shuffle_buffer,
            batch_transform=PhotometricBatchTransform() if self.photometric_aug else None,
            seed=self.seed,
            skip_counter=self._skip_counter,
            # decode only the K views used; the transform then keeps all K of them
            select_views=StratifiedViews(self.views_per_group),
            shard_stages=self._shard_stages(),
            step=self._global_step,
            **self._ranks(),
        )
        return self._loader(stream, persistent=True)

    def _shard_stages(self) -> list[tuple[int, list[str]]] | None:
        """``category_schedule`` as the training shards of each stage."""
        if self.category_schedule is None:
            return None
        from lightning_canon.data.synthetic import category_of_shard

        shards = self._resolved("train")
        category_shards(shards, [], "train_shards", every=False)  # one category per shard
        order = self.train_categories or list(dict.fromkeys(map(category_of_shard, shards)))
        stages = []
        for start, names in self.category_schedule:
            if names is None:
                names = order
            elif isinstance(names, int):
                names = order[:names]
            outside = [c for c in names if c not in order]
            if outside:
                raise StageError(
                    f"category_schedule: {', '.join(outside)} at step {start} is not a "
                    f"training category ({', '.join(order)})"
                )
            whole = set(names) == set(order)
            stages.append((start, shards if whole else category_shards(shards, names)))
        return stages

    def eval_dataloader(
        self,
        shards: str | list[str],
        with_ground_truth: bool = True,
        views: str | int = "all",
        max_groups: int | None = None,
    ) -> DataLoader:
        """One deterministic pass over ``shards`` (a pattern as ``train_shards``), no augmentation.

        Args:
            shards: brace pattern, glob or comma list, or a list of shard paths.
            with_ground_truth: add ``R_cam_obj`` and ``symmetry`` (from ``gt.json``).
            views: ``"all"`` stored views per group, or ``k`` stratified (middle-of-stratum) views.
            max_groups: read at most this many groups; None: ``max_eval_groups``.
        """
        transform = EvalTransform(
            self.crop_size,
            self.crop_padding,
            self.num_points,
            views,
            with_ground_truth,
            self.pca_alignment,
        )
        stream = GroupStream(
            expand_shards(shards),
            transform,
            self.groups_per_batch,
            with_ground_truth=with_ground_truth,
            max_groups=self.max_eval_groups if max_groups is None else max_groups,
            seed=self.seed,
            skip_counter=self._skip_counter,
            **self._ranks(),
        )
        return self._loader(stream, persistent=False)

    def _val_sets(self) -> dict[str, str | list[str] | None]:
        sets = {
            "mapping": self.mapping_shards,
            "val": self.val_shards,
            "frames": self.frames_shards,
        }
        if self.train_categories is not None:  # the shard lists that setup restricted
            sets.update({n: self._resolved(n) for n in _CATEGORY_SETS if sets.get(n) is not None})
        return sets

    @property
    def val_loader_names(self) -> list[str]:
        """Names of :meth:`val_dataloader`'s loaders in order (``dataloader_idx`` -> name):
        ``mapping``, ``val``, ``frames``, those configured."""
        return [name for name, shards in self._val_sets().items() if shards is not None]

    def val_dataloader(self) -> list[DataLoader]:
        """``[mapping, val, frames]`` loaders (those configured, see :attr:`val_loader_names`);
        ``frames`` is read without ground truth."""
        sets = self._val_sets()
        return [
            self.eval_dataloader(sets[name])
            if name != "frames"
            else self.eval_dataloader(
                sets[name], with_ground_truth=False, max_groups=self.max_frames_groups
            )
            for name in self.val_loader_names
        ]

    def test_dataloader(self) -> DataLoader:
        """Held-out shards, evaluation batches with ground truth."""
        if self.heldout_shards is None:
            raise ValueError("heldout_shards is not configured")
        return self.eval_dataloader(self.heldout_shards)

    def _loader(self, stream: GroupStream, persistent: bool) -> DataLoader:
        if self.num_workers > 0:
            single_threaded_opencv()
        return PrefetchingDataLoader(
            stream,
            batch_size=None,  # the stream collates in the workers
            num_workers=self.num_workers,
            persistent_workers=persistent and self.num_workers > 0,
            pin_memory=torch.cuda.is_available(),
        )


# The shard sets that ``train_categories`` restricts: those of the training categories.
_CATEGORY_SETS = ("train", "val", "mapping")


def category_shards(
    shards: list[str], categories: list[str], what: str = "shards", every: bool = True
) -> list[str]:
    """The shards of ``categories`` among ``shards`` written one category per shard.

    A shard's category is read from its name, ``{split}-{category}-{index:06d}.tar``
    (:func:`lightning_canon.data.synthetic.category_of_shard`).

    Args:
        shards: expanded shard paths.
        categories: the categories to keep.
        what: how errors name the set (e.g. ``"train_shards"``).
        every: every category must have a shard; False: at least one must.

    Raises:
        ManifestError: a shard that holds several categories (its name names none), or no shard
            of a category named (``every``) or of any (not ``every``).
    """
    from lightning_canon.data.synthetic import category_of_shard

    named = {shard: category_of_shard(shard) for shard in shards}
    mixed = [shard for shard, category in named.items() if category is None]
    if mixed:
        raise ManifestError(  # train.py: one line, exit 2
            f"train_categories needs {what} written one category per shard "
            f"(data_prep.synthetic --shard-by-category); {mixed[0]} holds several"
        )
    missing = [c for c in categories if c not in set(named.values())]
    if missing and (every or len(missing) == len(categories)):
        raise ManifestError(f"train_categories: {what} hold no shard of {', '.join(missing)}")
    wanted = set(categories)
    return [shard for shard, category in named.items() if category in wanted]


def check_category_schedule(schedule: list[tuple[int, list[str] | int | None]]) -> None:
    """Refuse (:class:`~lightning_canon.data.pipeline.StageError`) a ``category_schedule``
    that is empty, does not start at step 0, has steps that do not increase, or names no
    category in a stage (an empty list, or a number below 1)."""
    stages = []
    for start, names in schedule:
        if names is None:  # every training category: never empty
            names = range(1)
        elif isinstance(names, int):  # the first n: empty below 1
            names = range(max(names, 0))
        stages.append((start, names))
    try:
        check_shard_stages(stages)
    except StageError as exn:
        raise StageError(f"category_schedule: {exn}") from None


def _check_labelled(name: str, shard: str) -> None:
    """Refuse a labelled set whose first sample has no ``gt.json`` (e.g. uCO3D shards).

    Read with ground truth, every such sample would be skipped; unlabelled multi-view
    sequences belong in ``frames_shards``. Only the first sample's tar headers are read; a
    shard that cannot be opened is left to the reader (which skips and counts it).
    """
    members: set[str] = set()
    try:
        with (
            contextlib.closing(storage.open_shard(shard)) as stream,
            tarfile.open(fileobj=stream, mode="r|*") as tar,
        ):
            key = None
            for info in tar:
                stem, _, member = info.name.partition(".")
                if key is not None and stem != key:
                    break
                key = stem
                members.add(member)
    except (OSError, tarfile.TarError, ValueError):
        return
    if members and schema.GROUND_TRUTH not in members:
        raise ValueError(
            f"{name}_shards: {shard} has no {schema.GROUND_TRUTH} (no pose labels); "
            "unlabelled multi-view sequences (uCO3D) belong in frames_shards"
        )


_IGNORED_GENERATION_KEYS = frozenset({"out_dir", "workers", "progress"})


def _plain(value: Any) -> Any:
    """``value`` as plain data (numbers, strings, None, lists, tuples, dicts); TypeError if not.

    Paths become strings and numpy scalars numbers; subclasses of the plain types become the
    types themselves, so that a checkpoint holding them loads with ``weights_only=True``.
    """
    for plain in (bool, int, float, str):
        if isinstance(value, plain):
            return plain(value)
    if value is None:
        return None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, np.generic):
        return _plain(value.item())
    if isinstance(value, dict):
        return {_plain(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        items = [_plain(v) for v in value]
        return items if isinstance(value, list) else tuple(items)
    raise TypeError(f"{type(value).__name__} is not plain data")


def _make_plain(hparams: dict[str, Any]) -> None:
    """Make the saved arguments plain data in place; one that cannot be is dropped (warned)."""
    for key in list(hparams):
        try:
            hparams[key] = _plain(hparams[key])
        except TypeError as exn:
            del hparams[key]
            rank_zero_warn(f"the datamodule argument {key!r} is not stored in checkpoints ({exn})")


def _same_generation(synthetic: dict[str, Any], manifest: Path) -> bool:
    """Whether ``manifest`` records the generator arguments of ``synthetic`` (those given).

    Arguments that do not change the output (folder, worker count, progress bar) and
    arguments left to the generator's default are not compared; an unreadable manifest
    counts as different.
    """
    try:
        recorded = json.loads(manifest.read_text()).get("arguments", {})
    except (OSError, ValueError, AttributeError):
        return False
    for key, value in synthetic.items():
        if key in _IGNORED_GENERATION_KEYS or value is None:
            continue
        if isinstance(value, (list, tuple)):
            value = list(value)
        if recorded.get(key) != value:
            return False
    return True
