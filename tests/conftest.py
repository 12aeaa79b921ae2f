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
