"""The type checker (``make typecheck``, part of ``make test``) fails on a type error: mypy, run
as the Makefile runs it (the project's ``[tool.mypy]`` in pyproject.toml), on a package this
test writes into its tmp dir with two planted errors:

* the defect mypy was brought in for: the loop's gc callback called ``get`` on a
  ``LoopSide``, which has none; the AttributeError was swallowed inside the gc callback and
  status ``loop.gc_runs`` could never rise;
* an error in a function without annotations, which mypy skips unless ``check_untyped_defs``.

Checking the project itself is left to ``make typecheck``: a cold run takes a while, and the
planted package alone already proves the configuration is the one that catches them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PLANTED = '''
from piezod.runtime.link import LoopSide


def on_gc(phase: str, info: dict[str, int], link: LoopSide) -> None:
    if phase == "start":
        link.set("gc_runs", link.get("gc_runs") + 1)


def untyped(link):
    ticks: int = "many"
    return ticks
'''


def test_the_project_config_fails_on_planted_type_errors(tmp_path):
    pytest.importorskip("mypy", reason="mypy comes with the dev extra (make test installs it)")
    pkg = tmp_path / "planted"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "gc_count.py").write_text(PLANTED)
    r = subprocess.run([sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml"),
                        "--cache-dir", str(tmp_path / "cache"), "--no-error-summary", str(pkg)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out
    lines = {ln.split(str(pkg) + "/", 1)[-1] for ln in r.stdout.splitlines()}
    assert lines == {
        'gc_count.py:7: error: "LoopSide" has no attribute "get"  [attr-defined]',
        'gc_count.py:11: error: Incompatible types in assignment (expression has type "str", variable has type '
        '"int")  [assignment]',
    }, out
