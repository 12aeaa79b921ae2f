"""A test run that leaves an untracked file in the checkout fails (tests/conftest.py's session hooks).

Shown on a git repository of the test's own, so the real checkout is never written: a pytest run in
a subprocess, with this suite's conftest as a plugin, looks at that repository instead."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run_in(tree: Path, body: str) -> subprocess.CompletedProcess:
    (tree / "probe").mkdir(exist_ok=True)
    probe = tree / "probe" / "test_probe.py"
    probe.write_text(body)
    subprocess.run(["git", "-C", str(tree), "add", "probe/test_probe.py"], check=True, capture_output=True)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "tests.conftest",
                           str(probe)], cwd=REPO, capture_output=True, text=True, timeout=120,
                          env={"PATH": "/usr/bin:/bin", "PAYLOAD_SITL_CHECKED_TREE": str(tree), "HOME": str(tree),
                               "PYTHONPATH": str(REPO)})


def test_a_run_that_leaves_an_untracked_file_fails_and_names_it(tmp_path):
    tree = tmp_path / "checkout"
    tree.mkdir()
    subprocess.run(["git", "init", "-q", str(tree)], check=True)
    (tree / ".gitignore").write_text("ignored/\n__pycache__/\n")  # as the real checkout ignores its caches
    clean = _run_in(tree, "def test_writes_only_ignored(tmp_path):\n"
                          f"    import os; os.makedirs({str(tree / 'ignored')!r}, exist_ok=True)\n"
                          f"    open({str(tree / 'ignored' / 'cache.bin')!r}, 'w').write('x')\n")
    assert clean.returncode == 0, clean.stdout + clean.stderr
    dirty = _run_in(tree, "def test_writes_into_the_tree():\n"
                          f"    open({str(tree / 'mav.tlog')!r}, 'w').write('x')\n")
    assert dirty.returncode == 1, dirty.stdout + dirty.stderr
    assert "1 passed" in dirty.stdout  # the test itself passed: the run fails for what it left
    assert "left 1 untracked file(s) in the checkout: mav.tlog" in dirty.stdout
