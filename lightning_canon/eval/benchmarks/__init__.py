"""Benchmark adapters: each benchmark's on-disk format -> :class:`~.common.EvalRecord` s.

Every adapter has ``name``, ``entries(root, split) -> list[str]`` (cheap listing of entry ids:
annotation files, images or sequences) and ``load(root, entry, split) -> list[EvalRecord |
EntryFault]`` (one record per annotated object; a fault for each object that cannot be
converted; an :class:`~.common.EntryFault` raised for a whole broken entry).
:func:`~.common.record_to_group` turns a record into the shared evaluation sample; the offline
converter is ``python -m data_prep.benchmarks NAME --root ROOT --out OUT``.
"""

from __future__ import annotations

from typing import Any

from lightning_canon.eval.benchmarks.common import EntryFault, EvalRecord, record_to_group

__all__ = ["BENCHMARKS", "EntryFault", "EvalRecord", "get_adapter", "record_to_group"]

# name -> "module:class", imported on demand so importing the registry stays cheap.
BENCHMARKS: dict[str, str] = {
    "pascal3d": "lightning_canon.eval.benchmarks.pascal3d:Pascal3DAdapter",
    "objectnet3d": "lightning_canon.eval.benchmarks.objectnet3d:ObjectNet3DAdapter",
    "imagenet3d": "lightning_canon.eval.benchmarks.imagenet3d:ImageNet3DAdapter",
    "real275": "lightning_canon.eval.benchmarks.real275:Real275Adapter",
    "omni6dpose": "lightning_canon.eval.benchmarks.omni6dpose:Omni6DPoseAdapter",
    "objectron": "lightning_canon.eval.benchmarks.objectron:ObjectronAdapter",
}


def get_adapter(name: str, **kwargs: Any) -> Any:
    """Instantiate the adapter registered as ``name`` (``kwargs`` go to its constructor)."""
    import importlib

    key = name.strip().lower()
    if key not in BENCHMARKS:
        raise KeyError(f"unknown benchmark {name!r}; choose from {sorted(BENCHMARKS)}")
    module, cls = BENCHMARKS[key].split(":")
    return getattr(importlib.import_module(module), cls)(**kwargs)
