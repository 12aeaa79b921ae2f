"""Fixtures shared across test modules."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest


_ROOT = Path(__file__).resolve().parent.parent
# Where numba caches the project's kernels by default: __pycache__ beside each source file.
_KERNEL_PACKAGES = ("gcs", "sitl_plant", "protocol")


def compiled_kernels(cache_dirs) -> set[str]:
    """The modules (``plant_kernel``, ...) with a numba cache index (``*.nbi``) under ``cache_dirs``."""
    return {p.name.split(".")[0] for d in cache_dirs if d.exists() for p in d.rglob("*.nbi")}


@pytest.fixture(scope="session")
def cold_lockstep_demo(tmp_path_factory):
    """`gcs demo --lockstep` (the paper's 20 s figure-eight) as a newcomer runs it on a fresh clone:
    nothing compiled yet in either process. One flight serves the cold-start test
    (tests/test_startup.py) and the over-the-wire results (tests/test_sitl.py, test_recording.py).

    On a fresh clone (CI) nothing in the checkout is compiled yet either: the flight compiles into
    numba's own cache there, and the rest of the suite loads those kernels instead of compiling
    them a second time (25-40 s here). Its modules run first for that (``pytest_collection_modifyitems``).
    Where the checkout holds compiled kernels already, it flies on an empty cache of its own.
    """
    root = tmp_path_factory.mktemp("cold-demo")
    out = root / "run"
    env = dict(os.environ)
    in_tree = [_ROOT / package for package in _KERNEL_PACKAGES]
    if "NUMBA_CACHE_DIR" not in os.environ and not compiled_kernels(in_tree):
        cache_dirs = in_tree
    else:
        cache = root / "numba-cache"
        cache.mkdir()
        env["NUMBA_CACHE_DIR"] = str(cache)
        cache_dirs = [cache]
    run = subprocess.run([sys.executable, "-m", "gcs.cli", "demo", "--lockstep", "--duration", "20", "--quiet",
                          "--out", str(out)], env=env, capture_output=True, text=True, timeout=900)
    return SimpleNamespace(run=run, out=out, compiled_kernels=lambda: compiled_kernels(cache_dirs))


# The modules whose tests share the cold demo run first, in their own order: then on a fresh clone the
# demo is the first flight and compiles into the checkout's cache (see cold_lockstep_demo). Whole
# modules move, so that no module's fixtures are set up twice.
_COLD_DEMO_MODULES = ("test_recording.py", "test_sitl.py", "test_startup.py")


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: item.path.name not in _COLD_DEMO_MODULES)  # stable: the order within stays


# -- a test run leaves the checkout as it found it ----------------------------------------------
# Everything a test writes goes to its tmp_path (MAVProxy runs there too); files git ignores
# (caches, runs/) are not looked at. A run that leaves a new untracked file fails, naming it.

# The checkout looked at; tests/test_tree_clean.py points it at a repository of its own.
_REPO = os.environ.get("PAYLOAD_SITL_CHECKED_TREE") or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def untracked_files() -> set[str] | None:
    """Untracked, not ignored files of the checkout; None where this is not a git checkout."""
    try:
        out = subprocess.run(["git", "-C", _REPO, "status", "--porcelain", "--untracked-files=all"],
                             capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return {line[3:] for line in out.stdout.splitlines() if line.startswith("?? ")}


def pytest_sessionstart(session):
    session.config._untracked_at_start = untracked_files()


def pytest_sessionfinish(session, exitstatus):
    before = getattr(session.config, "_untracked_at_start", None)
    after = untracked_files()
    if before is None or after is None:
        return
    left = sorted(after - before)
    if left:
        session.config._left_in_tree = left
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    left = getattr(config, "_left_in_tree", None)
    if left:
        terminalreporter.write_line(f"FAILED: the test run left {len(left)} untracked file(s) in the checkout: "
                                    + ", ".join(left[:20]), red=True)
