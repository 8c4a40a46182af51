"""numba's cache keyed by piezod's sources (piezod/_kernelcache.py): numba checks a cached kernel
against its own file only, so a callee edited in another module would keep its old machine code
in the compiled tick; every piezod source's contents name the cache directory instead."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import piezod
from piezod import _kernelcache as kc


def tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


def test_any_change_to_any_source_file_changes_the_hash(tmp_path: Path):
    root = tree(tmp_path / "pkg", {"runtime/tick.py": "from pkg.model import twin\n", "model/twin.py": "A = 1\n"})
    first = kc.source_hash(root)
    assert kc.source_hash(root) == first  # the same sources, the same cache
    (root / "model/twin.py").write_text("A = 2\n")  # the callee only: numba's own check misses this
    second = kc.source_hash(root)
    assert second != first
    (root / "model/twin.py").rename(root / "model/twin2.py")  # a file moved, contents unchanged
    assert kc.source_hash(root) not in (first, second)
    (root / "model/twin2.py").rename(root / "model/twin.py")
    (root / "notes.txt").write_text("not a source")
    assert kc.source_hash(root) == second


@pytest.mark.parametrize("given, expect", [
    ("", "{root}/__pycache__/numba-{h}"),                         # default: where numba's in-tree cache is
    ("{root}/__pycache__/numba-{h}", "{root}/__pycache__/numba-{h}"),  # a parent piezod's, same sources
    ("/elsewhere/__pycache__/numba-0123456789abcdef", "{root}/__pycache__/numba-{h}"),  # a parent's, other sources
    ("/data/numba", "/data/numba/piezod-{h}"),                      # the user's own directory
    ("/data/numba/piezod-{h}", "/data/numba/piezod-{h}"),           # … as a parent piezod set it
    ("/data/numba/piezod-0123456789abcdef", "/data/numba/piezod-{h}"),  # … for other sources
])
def test_the_cache_directory_for_each_environment(tmp_path: Path, given: str, expect: str):
    root = tree(tmp_path / "pkg", {"a.py": "x = 1\n"})
    h = kc.source_hash(root)
    env = {"NUMBA_CACHE_DIR": given.format(root=root, h=h)} if given else {}
    assert kc.cache_dir(env, root) == expect.format(root=root, h=h)


def test_off_leaves_numbas_cache_alone(tmp_path: Path):
    assert kc.cache_dir({"PIEZOD_NUMBA_CACHE": "off", "NUMBA_CACHE_DIR": "/x"}, tmp_path) is None


def test_a_process_that_imports_piezod_compiles_into_the_hashed_directory():
    """A real interpreter: importing piezod sets numba's cache (numba imported after it, and
    before it), and a process it starts keeps the same directory."""
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "PIEZOD_NUMBA_CACHE")}
    want = str(Path(piezod.__file__).resolve().parent / "__pycache__" / f"numba-{kc.source_hash()}")
    for code in ("import piezod, numba; print(numba.config.CACHE_DIR)",
                 "import numba, piezod; print(numba.config.CACHE_DIR)",
                 "import piezod, subprocess, sys; print(subprocess.run([sys.executable, '-c', "
                 "'import numba, piezod; print(numba.config.CACHE_DIR)'], capture_output=True, text=True, "
                 "check=True).stdout.strip())"):
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                             timeout=120)
        assert out.stdout.strip() == want, code
