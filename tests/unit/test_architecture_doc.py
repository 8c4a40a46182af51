"""docs/architecture.md prints the supervisor's table: the doc and the code must say the same."""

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
