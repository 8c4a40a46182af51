"""The import contracts of pyproject.toml ([tool.importlinter], run by `make test`) catch what they
are meant to: checked on a copy of the packages with one offending module added."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from piezod.testing import tied_run

ROOT = Path(__file__).resolve().parents[2]
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def lint_copy(tmp_path: Path, module: str, source: str) -> subprocess.CompletedProcess:
    """lint-imports on a copy of piezod and the drivers with ``module`` (a dotted name) added."""
    ignore = shutil.ignore_patterns("__pycache__")
    shutil.copytree(ROOT / "piezod", tmp_path / "piezod", ignore=ignore)
    shutil.copytree(ROOT / "drivers", tmp_path / "drivers", ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    base = tmp_path / "drivers" if module.startswith("piezod_") else tmp_path
    (base / Path(*module.split("."))).with_suffix(".py").write_text(source)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(tmp_path / "drivers")])}
    return tied_run([str(LINT_IMPORTS), "--no-cache"], cwd=tmp_path, env=env, capture_output=True, text=True,
                    timeout=120)


@pytest.mark.parametrize(("module", "source", "broken", "needles"), [
    ("piezod.control.upward", "from piezod.runtime import loop\n", "piezod's layers",
     ["piezod.control is not allowed to import piezod.runtime", "piezod.control.upward -> piezod.runtime.loop (l.1)"]),
    ("piezod.model.upward", "import piezod.daemon\n", "piezod's layers",
     ["piezod.model is not allowed to import piezod.daemon", "piezod.model.upward -> piezod.daemon (l.1)"]),
    ("piezod.runtime.uses_doubles", "from piezod.testing import NullDriver\n", "piezod's layers",
     ["piezod.runtime is not allowed to import piezod.testing"]),
    ("piezod.identify.sim", "from piezod_sim import SimDriver\n", "the core (piezod) imports no driver package",
     ["piezod is not allowed to import piezod_sim", "piezod.identify.sim -> piezod_sim (l.1)"]),
    ("piezod_sim.upward", "from piezod.runtime.loop import LoopCore\n", "drivers import only piezod.driver",
     ["piezod_sim is not allowed to import piezod.runtime", "piezod_sim.upward -> piezod.runtime.loop (l.1)"]),
    ("piezod_nidaqmx.borrow", "from piezod_sim import plate\n", "drivers do not import each other",
     ["piezod_nidaqmx is not allowed to import piezod_sim"]),
])
def test_an_offending_import_breaks_its_contract(tmp_path, module, source, broken, needles):
    r = lint_copy(tmp_path, module, source)
    assert r.returncode == 1, r.stdout + r.stderr
    out = " ".join(r.stdout.split())  # the report wraps long contract names
    assert f"{broken}" in out and "BROKEN" in out
    for needle in needles:
        assert needle in out
