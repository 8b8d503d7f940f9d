"""The host-allocator setting applied by train.py."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_applied_once_and_environment_wins():
    code = textwrap.dedent(
        """
        import json
        from lightning_canon.host_memory import retain_freed_memory
        first = retain_freed_memory()
        print(json.dumps([first, retain_freed_memory() is first]))
        """
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert run.stdout.strip() == '[{"mmap_threshold": true, "trim_threshold": true}, true]'
    env_run = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={**__import__("os").environ, "MALLOC_TRIM_THRESHOLD_": "131072"},
    )
    assert (
        '"trim_threshold": false' in env_run.stdout and '"mmap_threshold": true' in env_run.stdout
    )
