"""Per-category yaw symmetry classes for symmetry-aware evaluation.

Classes (the paper's "LLM-Derived Symmetry Labels" appendix; the paper's class infinity is
written 0, as in its prompt):

- 0: continuous about the object's up axis (+y); yaw is unrecoverable (bottle, can, bowl).
- 1: asymmetric, a unique front (the default class: vehicles, electronics, most furniture).
- 2: 180 deg ambiguity, front and back look alike (bench, pillow, barbell, pen).
- 4: 90 deg ambiguity, all four cardinal views alike (square table, box).

The table ``symmetry.csv`` (``category,symmetry_class``, one header line) ships as package data.
How its rows were derived:

- The 12 rows the paper prints as sample annotations (aeroplane ... basket, ImageNet3D names)
  are copied verbatim from the paper.
- Every other row was assigned by hand, here, following the class definitions of the paper's
  prompt applied to the category's typical geometry. The paper's full LLM-generated CSV was not
  available, so individual labels may differ from the published numbers' labels.
- Coverage: Pascal3D+ (12 categories), ObjectNet3D (its 100 categories, which include the
  20-category Common3D split of the paper's per-category table: backpack, bench, bicycle, bus,
  car, cellphone, chair, sofa, cup, hair_dryer, keyboard, laptop, microwave, motorbike, mouse,
  remote_control, suitcase, toaster, toilet, tvmonitor), REAL275 (bottle, bowl, camera, can,
  laptop, mug), Objectron (bike, book, bottle, camera, cereal_box, chair, cup, laptop, shoe),
  the synthetic world's categories (:data:`lightning_canon.data.procedural.SYMMETRY`, which a
  test holds against this table: e.g. car, van, chair, mug, airplane: 1; bottle, can, lamp,
  vase: 0; bench, coffee_table, pail: 2; table, drone, stool: 4) and the aliases the paper's
  tables use (couch, motorcycle, tv, phone, hairdryer, remote). ImageNet3D is covered through
  its ObjectNet3D categories and the paper's samples only. Omni6DPose's categories are not
  listed: its adapter takes each object's own symmetry label from the dataset's object
  metadata (and the REAL275 adapter applies NOCS's per-object rule, which makes a mug with a
  hidden handle class 0).
- Judgement calls: diningtable is 2 (mostly rectangular) while the synthetic ``table`` is
  square (4); bucket is 0 (handle-less) while the synthetic ``pail`` carries a bail handle
  (2); cup is 0 (handle-less in Objectron; the prompt treats cylinders as continuous) while
  mug is 1 (handle); suitcase is 2 (front and back alike).

Names are normalised before lookup: lower case, spaces and hyphens become underscores.
"""

from __future__ import annotations

import csv
import functools
import io
from importlib import resources
from os import PathLike

__all__ = ["load_symmetry_table", "normalize_category", "symmetry_of"]

_VALID_CLASSES = (0, 1, 2, 4)


def normalize_category(category: str) -> str:
    """Lower-case, strip, and map spaces and hyphens to underscores ("Dining Table" -> ...)."""
    return category.strip().lower().replace(" ", "_").replace("-", "_")


def _parse(text: str, source: str) -> dict[str, int]:
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None or [h.strip() for h in header] != ["category", "symmetry_class"]:
        raise ValueError(f"{source}: expected header 'category,symmetry_class', got {header}")
    table: dict[str, int] = {}
    for line_no, row in enumerate(reader, start=2):
        if not row or not "".join(row).strip():
            continue
        if len(row) != 2:
            raise ValueError(f"{source}:{line_no}: expected 2 columns, got {row}")
        name, value = normalize_category(row[0]), row[1].strip()
        if not value.lstrip("-").isdigit() or int(value) not in _VALID_CLASSES:
            raise ValueError(
                f"{source}:{line_no}: symmetry_class must be one of {_VALID_CLASSES}, got {value!r}"
            )
        if name in table and table[name] != int(value):
            raise ValueError(f"{source}:{line_no}: conflicting duplicate category {name!r}")
        table[name] = int(value)
    return table


@functools.lru_cache(maxsize=1)
def _packaged_table() -> dict[str, int]:
    text = resources.files("lightning_canon.eval").joinpath("symmetry.csv").read_text("utf-8")
    return _parse(text, "lightning_canon/eval/symmetry.csv")


def load_symmetry_table(path: str | PathLike | None = None) -> dict[str, int]:
    """Read a ``category,symmetry_class`` CSV into a dict (a fresh copy each call).

    Args:
        path: CSV file; None reads the table shipped with the package.

    Returns:
        Normalised category name -> class in {0, 1, 2, 4}.
    """
    if path is None:
        return dict(_packaged_table())
    with open(path, encoding="utf-8") as f:
        return _parse(f.read(), str(path))


def symmetry_of(
    category: str,
    table: dict[str, int] | None = None,
    default: int | None = None,
) -> int:
    """Symmetry class of a category.

    Args:
        category: Category name (normalised with :func:`normalize_category`).
        table: Lookup table; None uses the packaged one.
        default: Class for categories missing from the table. None (the default) raises, so a
            typo or an uncovered dataset cannot silently evaluate as asymmetric; pass 1 to
            treat unknown categories as asymmetric, the paper prompt's default class.

    Returns:
        The class, one of 0, 1, 2, 4.

    Raises:
        KeyError: Unknown category and no default.

    Example:
        >>> symmetry_of("Bottle"), symmetry_of("bench"), symmetry_of("table")
        (0, 2, 4)
    """
    if default is not None and default not in _VALID_CLASSES:
        raise ValueError(f"default must be one of {_VALID_CLASSES} or None, got {default!r}")
    lookup = _packaged_table() if table is None else table
    name = normalize_category(category)
    if name in lookup:
        return lookup[name]
    if default is not None:
        return default
    raise KeyError(
        f"unknown category {category!r} (normalised {name!r}) in the symmetry table; add it to "
        "the CSV, pass table=, or pass default= (e.g. 1 for asymmetric)"
    )
