"""docs/architecture.md prints the supervisor's table, the daemon's services and the three paths (a
tick, a command, a run): the doc and the code must say the same."""

import importlib
import re
from pathlib import Path

from piezod.runtime.states import Refusal, State
from piezod.runtime.supervisor import TABLE, Ev

DOC = Path(__file__).resolve().parents[2] / "docs" / "architecture.md"


def doc_rows() -> dict[tuple[str, str], tuple[str, str]]:
    rows = {}
    for line in DOC.read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0] in {s.name.lower() for s in State} and cells[1] in {e.name.lower() for e in Ev}:
            rows[(cells[0], cells[1])] = (cells[2], cells[3])
    return rows


def code_rows() -> dict[tuple[str, str], tuple[str, str]]:
    rows = {}
    for (st, ev), out in TABLE.items():
        if isinstance(out, Refusal):
            rows[(st.name.lower(), ev.name.lower())] = (f"refused: {out.name.lower()}", "")
        else:
            to, actions = out
            rows[(st.name.lower(), ev.name.lower())] = (to.name.lower(), ", ".join(a.name.lower() for a in actions))
    return rows


def test_the_documented_transitions_are_the_supervisors_table():
    doc, code = doc_rows(), code_rows()
    assert set(doc) == set(code), (sorted(set(doc) ^ set(code)))
    for key in code:
        assert doc[key] == code[key], key


# -- the services and the three paths (a tick, a command, a run) -------------------------------------
REF = re.compile(r"`(piezod/[\w/]+\.py)` `([A-Za-z_][\w.]*)`")
PATH_SECTIONS = ("## The daemon's services", "## A tick (loop process)", "## A command (daemon process, then the loop)",
                 "## A run")


def section(title: str) -> str:
    text = DOC.read_text(encoding="utf-8")
    start = text.index(title)
    end = text.find("\n## ", start + len(title))
    return text[start:end if end >= 0 else None]


def resolve(path: str, dotted: str):
    mod = importlib.import_module(path.removesuffix(".py").replace("/", "."))
    obj = mod
    for part in dotted.split("."):
        obj = getattr(obj, part)  # AttributeError: the doc names what the code does not have
    return obj


def test_every_module_class_and_method_the_paths_name_exists():
    refs = [(title, m) for title in PATH_SECTIONS for m in REF.finditer(section(title))]
    assert len(refs) >= 30, len(refs)  # the paths are written in checkable form (module, then name)
    missing = []
    for title, m in refs:
        try:
            resolve(m.group(1), m.group(2))
        except (AttributeError, ModuleNotFoundError) as exc:
            missing.append(f"{title}: {m.group(0)}: {exc}")
    assert not missing, "\n".join(missing)


def test_the_services_table_names_every_module_of_the_daemon_and_each_service_is_its_class():
    rows = {}
    for line in section("## The daemon's services").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0].startswith("`") and cells[1].startswith("`piezod/"):
            rows[cells[0].strip("`")] = cells[1].strip("`")
    modules = {f"piezod/daemon/{p.name}" for p in (DOC.parents[1] / "piezod" / "daemon").glob("*.py")}
    assert set(rows.values()) == modules - {"piezod/daemon/__init__.py", "piezod/daemon/core.py",
                                            "piezod/daemon/lock.py"}, sorted(modules - set(rows.values()))
    for cls, path in rows.items():
        assert isinstance(resolve(path, cls), type), (cls, path)
