"""The uCO3D metadata ORM, vendored unchanged from its owner for the tests only.

Source: https://github.com/facebookresearch/uco3d, commit 8f7075dbb3e9b18c33c4038c189815a001e295bc,
files ``uco3d/dataset_utils/orm_types.py``, ``orm_utils.py`` and ``annotation_types.py``
(Copyright (c) Meta Platforms, Inc. and affiliates; the repository's LICENSE is CC BY 4.0 and the
file headers name a BSD-style licence, both of which allow redistribution with attribution).
Only this ``__init__.py`` is ours. Needs ``sqlalchemy >= 2.0``; the tests skip without it.
"""
