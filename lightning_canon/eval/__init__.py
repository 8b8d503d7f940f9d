"""Evaluation: rotation metrics, convention mapping, the scoring protocol, symmetry labels."""

from lightning_canon.eval.mapping import (
    OracleMapping,
    apply_category_mappings,
    apply_mapping,
    convention_mapping,
    cube_rotations,
    fit_category_mappings,
    oracle_cube_mapping,
)
from lightning_canon.eval.metrics import (
    accuracy_at,
    rotation_error_deg,
    summarize,
    symmetric_rotation_error_deg,
    up_axis_error_deg,
)
from lightning_canon.eval.symmetry import load_symmetry_table, normalize_category, symmetry_of

__all__ = [
    "OracleMapping",
    "accuracy_at",
    "apply_category_mappings",
    "apply_mapping",
    "convention_mapping",
    "cube_rotations",
    "fit_category_mappings",
    "load_symmetry_table",
    "normalize_category",
    "oracle_cube_mapping",
    "rotation_error_deg",
    "summarize",
    "symmetric_rotation_error_deg",
    "symmetry_of",
    "up_axis_error_deg",
]
