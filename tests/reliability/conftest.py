"""Makes the reliability helpers, ``tests/inference_helpers.py`` and the shard and training
builders of ``tests/data`` and ``tests/training`` importable (pytest's importlib mode)."""

import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
for _path in (_HERE, _HERE.parent / "data", _HERE.parent / "training"):
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))
if str(_HERE.parent) not in sys.path:  # last: its sub-folders must not shadow real packages
    sys.path.append(str(_HERE.parent))
