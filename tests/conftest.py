"""Fixtures shared across test modules."""

from __future__ import annotations

import os
import subprocess
import sys
from types import SimpleNamespace

import pytest


@pytest.fixture(scope="session")
def cold_lockstep_demo(tmp_path_factory):
    """`gcs demo --lockstep` (the paper's 20 s figure-eight) as a newcomer runs it on a fresh clone:
    nothing compiled yet in either process (an empty NUMBA_CACHE_DIR). One flight serves the
    cold-start test (tests/test_startup.py) and the over-the-wire results (tests/test_sitl.py)."""
    root = tmp_path_factory.mktemp("cold-demo")
    cache = root / "numba-cache"
    cache.mkdir()
    out = root / "run"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    run = subprocess.run([sys.executable, "-m", "gcs.cli", "demo", "--lockstep", "--duration", "20", "--quiet",
                          "--out", str(out)], env=env, capture_output=True, text=True, timeout=900)
    return SimpleNamespace(run=run, out=out, cache=cache)
