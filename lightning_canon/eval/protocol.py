"""The evaluation protocol: one scoring path for validation and the ``evaluate`` command.

Both :class:`~lightning_canon.training.callbacks.PnPValidation` and
:func:`lightning_canon.eval.evaluation.evaluate` score single-view poses with these functions
(docs/design.md section 10):

1. :func:`fit_mappings`: one convention mapping ``B_c`` per category, ``R_gt ~ R_pred @ B_c``,
   fitted on a mapping set (symmetry-aware with each view's own class, robust; failed poses
   left out), plus a ``global`` mapping pooled over the set's asymmetric (class 1) views for
   categories the mapping set lacks (the frame is meant to be shared by all categories).
2. :func:`score`: per protocol (``mapped``: ``R_pred @ B_c``; ``unmapped``: ``B = I``;
   ``oracle``) the ``raw`` geodesic and ``symmetric`` errors (:func:`pose_errors`), a failed
   pose counting as 180 deg, summarised overall, as a category mean, per category and per
   symmetry class (class ``"1"`` is the asymmetric-only number) by :func:`summarize_errors`.
3. The ORACLE (:func:`oracle_mappings`): per category, the best of the 24 cube rotations chosen
   ON THE SCORED SET by the symmetry-aware Acc@30 over the posed views, ties broken by the
   median (:data:`ORACLE_CRITERION`). Acc@30 is the headline number the oracle bounds, and it
   is the research code's own choice (docs/fidelity.md); a failed view is a miss under every
   rotation, so it cannot move the choice. Tuned on the data it scores, the oracle is an upper
   bound, reported separately and never the headline.

Under DDP, :class:`GatheredRows` (a torchmetrics ``Metric`` with ``cat`` states) gathers every
rank's views before they are scored, so the medians are exact and identical on every rank.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from lightning_canon.eval.mapping import (
    OracleMapping,
    apply_category_mappings,
    convention_mapping,
    fit_category_mappings,
    oracle_cube_mapping,
)
from lightning_canon.eval.metrics import (
    rotation_error_deg,
    summarize,
    symmetric_rotation_error_deg,
)

__all__ = [
    "ERRORS",
    "ORACLE_CRITERION",
    "PROTOCOLS",
    "THRESHOLDS",
    "ConventionMappings",
    "GatheredRows",
    "PosePredictions",
    "Scores",
    "fit_mappings",
    "frame_shared",
    "map_predictions",
    "mapping_angles",
    "mapping_sources",
    "oracle_mappings",
    "pose_errors",
    "score",
    "summarize_errors",
]

PROTOCOLS = ("mapped", "unmapped", "oracle")
ERRORS = ("raw", "symmetric")
THRESHOLDS = (15.0, 30.0)
ORACLE_CRITERION = "acc30"
_EYE = torch.eye(3, dtype=torch.float64)


class PosePredictions(NamedTuple):
    """Single-view poses of one set with their ground truth, one row per view.

    Attributes:
        R_pred: (N, 3, 3) predicted ``R_cam_cube`` (the learned frame).
        R_gt: (N, 3, 3) ground-truth ``R_cam_obj`` (the dataset's frame).
        ok: (N,) bool, the views with a pose.
        symmetry: (N,) int64 symmetry class of each view.
        category: N category names.
    """

    R_pred: Tensor
    R_gt: Tensor
    ok: Tensor
    symmetry: Tensor
    category: list[str]

    @classmethod
    def of(cls, rows: Mapping[str, Any]) -> PosePredictions:
        """From a dict with these keys (float64, bool and int64 copies, checked)."""
        n = len(rows["category"])
        R_pred, R_gt = rows["R_pred"].double(), rows["R_gt"].double()
        ok = torch.as_tensor(rows["ok"]).bool().reshape(-1)
        sym = torch.as_tensor(rows["symmetry"]).long().reshape(-1)
        if (R_pred.shape, R_gt.shape, ok.shape, sym.shape) != ((n, 3, 3), (n, 3, 3), (n,), (n,)):
            raise ValueError(
                f"{n} categories but R_pred {tuple(R_pred.shape)}, R_gt {tuple(R_gt.shape)}, "
                f"ok {tuple(ok.shape)}, symmetry {tuple(sym.shape)}"
            )
        return cls(R_pred, R_gt, ok, sym, [str(c) for c in rows["category"]])


class ConventionMappings(NamedTuple):
    """The fitted ``R_gt ~ R_pred @ B``.

    Attributes:
        per_category: category name -> (3, 3) ``B_c``.
        global_B: (3, 3) mapping pooled over the asymmetric views, for the other categories;
            None when the mapping set has no posed asymmetric view (identity then).
    """

    per_category: dict[str, Tensor]
    global_B: Tensor | None


class Scores(NamedTuple):
    """What :func:`score` returns.

    Attributes:
        results: ``results[protocol][error]``: :func:`summarize_errors` of those errors.
        errors: ``errors[protocol][error]``: (N,) errors in degrees, NaN for a failed pose.
        oracle: category -> the ORACLE's chosen cube rotation (None without a posed view);
            empty when the oracle was not asked for.
    """

    results: dict[str, dict[str, dict[str, Any]]]
    errors: dict[str, dict[str, Tensor]]
    oracle: dict[str, OracleMapping | None]


def fit_mappings(preds: PosePredictions, inlier_deg: float = 30.0) -> ConventionMappings:
    """Per-category and global convention mappings from a mapping set's posed views.

    ``B_c`` is :func:`~lightning_canon.eval.mapping.fit_category_mappings` with each view's own
    class; ``global_B`` is :func:`~lightning_canon.eval.mapping.convention_mapping` over the
    posed class-1 views of every category. Without a posed view both are empty.
    """
    if not bool(preds.ok.any()):
        return ConventionMappings({}, None)
    per_category = fit_category_mappings(
        preds.R_pred, preds.R_gt, preds.category, preds.symmetry, ok=preds.ok, inlier_deg=inlier_deg
    )
    asym = preds.ok & (preds.symmetry == 1)
    global_B = None
    if bool(asym.any()):
        R_pred, R_gt = preds.R_pred[asym], preds.R_gt[asym]
        global_B = convention_mapping(R_pred, R_gt, 1, inlier_deg=inlier_deg)
    return ConventionMappings(per_category, global_B)


def mapping_angles(mappings: ConventionMappings, classes: Mapping[str, int]) -> dict[str, float]:
    """Category -> angle in degrees between its own mapping ``B_c`` and the pooled ``global_B``.

    Where one frame is shared by all categories, every ``B_c`` is the pooled mapping (the one
    that maps categories the mapping set lacks, such as held-out ones) and the angles are near
    0; a category whose frame is its own sits apart. Symmetry-aware with the category's class
    (:func:`~lightning_canon.eval.metrics.symmetric_rotation_error_deg`: ``B_c R_y`` is as good
    as ``B_c`` for an object symmetric about up). Empty without a pooled mapping.
    """
    if mappings.global_B is None or not mappings.per_category:
        return {}
    names = sorted(mappings.per_category)
    B = torch.stack([mappings.per_category[c].double() for c in names])
    pooled = mappings.global_B.double().expand_as(B)
    symmetry = torch.tensor([int(classes[c]) for c in names])
    return dict(zip(names, symmetric_rotation_error_deg(pooled, B, symmetry).tolist(), strict=True))


def frame_shared(
    angles: Mapping[str, float], classes: Mapping[str, int], threshold_deg: float = 30.0
) -> float | None:
    """Fraction of the asymmetric categories whose mapping is within ``threshold_deg`` of the
    pooled one (:func:`mapping_angles`): how far the learned frame is shared across categories.

    Over the asymmetric (class 1) categories, the ones the pooled mapping is fitted on and whose
    pose is unique; None when there are fewer than two (one category is its own pool).
    """
    asymmetric = [a for c, a in angles.items() if int(classes[c]) == 1]
    if len(asymmetric) < 2:
        return None
    return sum(a <= threshold_deg for a in asymmetric) / len(asymmetric)


def mapping_sources(categories: Sequence[str], mappings: ConventionMappings) -> dict[str, str]:
    """Category -> ``"category"``, ``"global"`` or ``"identity"``: which B it is mapped with."""
    fallback = "global" if mappings.global_B is not None else "identity"
    own = mappings.per_category
    return {c: "category" if c in own else fallback for c in sorted(set(categories))}


def map_predictions(
    R_pred: Tensor, categories: Sequence[str], mappings: ConventionMappings
) -> Tensor:
    """``R_pred_i @ B_{c(i)}``: the category's own B, else the global one, else the identity."""
    default = mappings.global_B if mappings.global_B is not None else _EYE
    return apply_category_mappings(R_pred, categories, mappings.per_category, default=default)


def oracle_mappings(preds: PosePredictions) -> dict[str, OracleMapping | None]:
    """ORACLE: per category the cube rotation with the best Acc@30 on these very views.

    Chosen over the posed views by :func:`~lightning_canon.eval.mapping.oracle_cube_mapping`
    with :data:`ORACLE_CRITERION` (module docstring); None for a category without one.
    """
    chosen: dict[str, OracleMapping | None] = {}
    for name in sorted(set(preds.category)):
        use = torch.tensor([c == name for c in preds.category], dtype=torch.bool) & preds.ok
        chosen[name] = (
            oracle_cube_mapping(
                preds.R_pred[use], preds.R_gt[use], preds.symmetry[use], ORACLE_CRITERION
            )
            if bool(use.any())
            else None
        )
    return chosen


def pose_errors(R_gt: Tensor, R: Tensor, symmetry: Tensor, ok: Tensor) -> dict[str, Tensor]:
    """``raw`` geodesic and ``symmetric`` errors (N,) in degrees, NaN where ``ok`` is False."""
    nan = torch.full((R.shape[0],), float("nan"), dtype=torch.float64)
    return {
        "raw": torch.where(ok, rotation_error_deg(R_gt, R).double(), nan),
        "symmetric": torch.where(ok, symmetric_rotation_error_deg(R_gt, R, symmetry).double(), nan),
    }


def _stats(summary: dict[str, float], group: str) -> dict[str, Any]:
    return {
        "median_deg": summary[f"{group}/median"],
        "acc15": summary[f"{group}/acc15"],
        "acc30": summary[f"{group}/acc30"],
        "count": int(summary[f"{group}/count"]),
    }


def summarize_errors(errors: Tensor, categories: Sequence[str], symmetry: Tensor) -> dict[str, Any]:
    """``overall``, ``category_mean``, ``per_category`` and ``per_symmetry_class`` statistics.

    Each is ``{"median_deg", "acc15", "acc30", "count"}`` from
    :func:`~lightning_canon.eval.metrics.summarize` (NaN counts as 180 deg); the symmetry
    classes are keyed ``"0"``, ``"1"`` (asymmetric only), ``"2"``, ``"4"``.
    """
    by_category = summarize(errors, categories, THRESHOLDS)
    classes = [str(int(s)) for s in symmetry.tolist()]
    by_class = summarize(errors, classes, THRESHOLDS)
    return {
        "overall": _stats(by_category, "overall"),
        "category_mean": _stats(by_category, "category_mean"),
        "per_category": {c: _stats(by_category, c) for c in sorted(set(categories))},
        "per_symmetry_class": {s: _stats(by_class, s) for s in sorted(set(classes))},
    }


def score(
    preds: PosePredictions, mappings: ConventionMappings | None, oracle: bool = True
) -> Scores:
    """Every protocol's errors and summaries on ``preds`` (module docstring).

    Args:
        preds: the scored set.
        mappings: from :func:`fit_mappings` on a mapping set; None leaves out ``mapped``.
        oracle: also score the ORACLE.

    Returns:
        :class:`Scores` for ``mapped`` (with ``mappings``), ``unmapped`` and ``oracle`` (if
        asked for), in :data:`PROTOCOLS` order.
    """
    rotations = {}
    if mappings is not None:
        rotations["mapped"] = map_predictions(preds.R_pred, preds.category, mappings)
    rotations["unmapped"] = preds.R_pred
    chosen: dict[str, OracleMapping | None] = {}
    if oracle:
        chosen = oracle_mappings(preds)
        cubes = {c: best.B for c, best in chosen.items() if best is not None}
        rotations["oracle"] = apply_category_mappings(
            preds.R_pred, preds.category, cubes, default=_EYE
        )
    errors = {p: pose_errors(preds.R_gt, R, preds.symmetry, preds.ok) for p, R in rotations.items()}
    results = {
        p: {e: summarize_errors(v, preds.category, preds.symmetry) for e, v in by_error.items()}
        for p, by_error in errors.items()
    }
    return Scores(results, errors, chosen)


class GatheredRows(Metric):
    """Rows of named tensors and a category name each, concatenated over ranks at ``compute``.

    Every state is a flat float64 ``cat`` state (a rank without rows then gathers as an empty
    vector of the same kind); the names travel as UTF-8 bytes, one newline-terminated name a
    row. ``compute`` (or :meth:`gather`) returns ``{field: (N, *shape) float64, "category": N
    names}``, or None when no rank has a row.

    Args:
        fields: field name -> shape of one row, e.g. ``{"R_pred": (3, 3), "ok": ()}``.
        **kwargs: passed to :class:`torchmetrics.Metric`.

    Example:
        >>> rows = GatheredRows({"ok": ()})
        >>> rows.update(["car", "mug"], ok=torch.tensor([True, False]))
        >>> rows.gather()["category"]
        ['car', 'mug']
    """

    full_state_update = False

    def __init__(self, fields: Mapping[str, tuple[int, ...]], **kwargs) -> None:
        super().__init__(**kwargs)
        self.set_dtype(torch.float64)
        self.fields = {name: tuple(shape) for name, shape in fields.items()}
        for name in (*self.fields, "names"):
            self.add_state(name, default=[], dist_reduce_fx="cat")

    def update(self, category: Sequence[str], **tensors: Tensor) -> None:
        """Add ``len(category)`` rows; ``tensors`` holds every field, ``(n, *shape)`` each."""
        n = len(category)
        for name, shape in self.fields.items():
            value = torch.as_tensor(tensors[name]).detach()
            if value.shape != (n, *shape):
                raise ValueError(f"{name} must have shape {(n, *shape)}, got {tuple(value.shape)}")
            getattr(self, name).append(value.to(self.device, torch.float64).reshape(-1))
        text = "".join(f"{str(c).replace(chr(10), ' ')}\n" for c in category).encode()
        self.names.append(torch.tensor(list(text), dtype=torch.float64, device=self.device))

    def gather(self) -> dict[str, Any] | None:
        """:meth:`compute`, or None without a call when no update was made and no rank waits.

        Under DDP every rank takes part in the gather, with rows or without.
        """
        distributed = torch.distributed.is_available() and torch.distributed.is_initialized()
        return self.compute() if distributed or self.update_count else None

    def compute(self) -> dict[str, Any] | None:
        """The rows of every rank, in rank order (see the class docstring)."""
        names = _cat(self.names)
        category = bytes(names.to(torch.uint8).tolist()).decode().split("\n")[:-1]
        if not category:
            return None
        out: dict[str, Any] = {"category": category}
        for name, shape in self.fields.items():
            out[name] = _cat(getattr(self, name)).cpu().reshape(len(category), *shape)
        return out


def _cat(state: list[Tensor] | Tensor) -> Tensor:
    """A ``cat`` state as one tensor: a list before the sync, a tensor after it."""
    if isinstance(state, Tensor) or state:
        return dim_zero_cat(state)
    return torch.zeros(0, dtype=torch.float64)
