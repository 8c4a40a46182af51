"""The docs say what the code does: the protocol's runs reply, and every docs/…md#anchor cited
in the repository names a heading that exists."""

import json
import re
import subprocess
from pathlib import Path

import pytest

from piezod.runlog.index import RunIndex

ROOT = Path(__file__).resolve().parents[2]


def documented_run_fields() -> list[str]:
    """The field list of the `piezod/<axis>/runs` row of docs/protocol.md's key table."""
    text = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    (row,) = [ln for ln in text.splitlines() if ln.startswith("| `piezod/<axis>/runs` |")]
    fields = re.search(r'"runs": \[\{([^}]*)\}\]', row)
    assert fields, f"no runs field list in {row!r}"
    return [f.strip() for f in fields.group(1).split(",")]


def test_the_documented_runs_fields_are_what_the_run_index_returns(tmp_path):
    index = RunIndex(tmp_path, "x")
    spec = {"kind": "square", "low_nm": 0.0, "high_nm": 10.0}
    index.started("x-1", "x", spec, 0.08, {"profile": "lab-plate"})
    index.ended("x-1", "finished: trajectory finished", {"rms_error_nm": 0.4}, 801)
    index.started("x-2", "x", spec, 0.08, {})  # the daemon was killed before it ended
    with index.path.open("a") as fh:  # what recover() notes for a repaired file
        fh.write(json.dumps({"event": "recovered", "run_id": "x-2", "unix": 0.0}) + "\n")
    finished, killed = index.runs()
    documented = documented_run_fields()
    assert len(documented) == len(set(documented))
    assert list(finished) == documented
    assert set(killed) == set(documented) | {"recovered"}  # the documented extra of a repaired file
    assert finished["outcome"] == "finished: trajectory finished" and finished["ticks"] == 801
    assert killed["outcome"] == "incomplete" and killed["metrics"] is None and killed["recovered"] is True
    text = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    for name in [*documented, "recovered", "incomplete"]:
        assert f"`{name}`" in text.split("**Runs** reply", 1)[1].split("**Events**", 1)[0], name


def headings(md: Path) -> set[str]:
    """GitHub's anchors of a Markdown file's headings: lowercase, punctuation dropped, spaces to -."""
    out = set()
    for line in md.read_text(encoding="utf-8").splitlines():
        m = re.match(r"#{1,6} (.*)", line)
        if m:
            out.add(re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-"))
    return out


def cited_anchors() -> list[tuple[str, str, str]]:
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    found = []
    for name in files:
        path = ROOT / name
        if path.suffix not in (".py", ".md", ".yaml", ".toml") or not path.is_file():
            continue
        for doc, anchor in re.findall(r"((?:docs/)?[\w-]+\.md)#([\w-]+)", path.read_text(encoding="utf-8")):
            target = (path.parent / doc) if not doc.startswith("docs/") else ROOT / doc
            found.append((name, str(target.relative_to(ROOT)) if target.exists() else doc, anchor))
    return found


def test_science_md_has_the_sections_the_code_cites():
    anchors = headings(ROOT / "docs" / "science.md")
    assert {"the-normalized-identifiable-form", "the-equivalence-family", "bibo-stability-classes",
            "the-control-law-and-its-misprint", "rate-independence", "table-1-as-printed"} <= anchors


@pytest.mark.parametrize(("source", "doc", "anchor"), cited_anchors())
def test_a_cited_anchor_exists(source, doc, anchor):
    path = ROOT / doc
    assert path.exists(), f"{source} cites {doc}, which does not exist"
    assert anchor in headings(path), f"{source} cites {doc}#{anchor}: no such heading"
