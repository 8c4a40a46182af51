"""Every name a tool imports from piezod exists: the benches, examples and tools under tools/ are
outside the type checker's scope (piezod/ and drivers/), and `make bench` once broke on a name a
rework moved (bench_stage imported SETTLE_S from piezod.runlog.logger after it went to
piezod.control.metrics). The imports are read from the source (ast), not run, so a bench's own
start-up cost is not paid here."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TOOLS = sorted((ROOT / "tools").rglob("*.py"))


def piezod_imports(path: Path) -> list[tuple[int, str, str]]:
    """(line, module, name) of every ``from piezod… import name`` in the file, at any depth."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and \
                (node.module == "piezod" or node.module.startswith("piezod.")):
            out.extend((node.lineno, node.module, a.name) for a in node.names if a.name != "*")
    return out


def missing(module: str, name: str) -> bool:
    mod = importlib.import_module(module)
    if hasattr(mod, name):
        return False
    try:
        importlib.import_module(f"{module}.{name}")  # a submodule: `from piezod.runlog import disk`
    except ModuleNotFoundError:
        return True
    return False


def test_the_tools_are_found():
    assert len(TOOLS) >= 20 and any(p.name == "bench_stage.py" for p in TOOLS)


@pytest.mark.parametrize("path", TOOLS, ids=[str(p.relative_to(ROOT)) for p in TOOLS])
def test_every_piezod_name_a_tool_imports_exists(path):
    bad = [f"{path.relative_to(ROOT)}:{line}: from {module} import {name}"
           for line, module, name in piezod_imports(path) if missing(module, name)]
    assert not bad, "names that piezod does not have: " + "; ".join(bad)


def test_the_check_finds_a_moved_name(tmp_path):
    planted = tmp_path / "bench_planted.py"
    planted.write_text("def main():\n    from piezod.runlog.logger import SETTLE_S\n")
    assert [(m, n) for _, m, n in piezod_imports(planted) if missing(m, n)] == [("piezod.runlog.logger", "SETTLE_S")]
