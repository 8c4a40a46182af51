"""piezod.inputs: the bounds every input file is read within (docs/safety.md#bounded-inputs), at
their edges; tests/faults/test_hostile_files.py refuses the hostile files themselves."""

from __future__ import annotations

import hashlib
import io
import os
import re

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from piezod import inputs
from piezod.config import DaemonConfig
from piezod.model.store import ProfileStore
from piezod.yamlfile import line_index

SMALL = inputs.Kind("a test file", 64, 8, max_lines=5)


def test_a_line_at_the_bound_is_read_and_one_byte_more_is_refused(tmp_path):
    f = tmp_path / "f.txt"
    f.write_text("12345678\n" * 5)
    assert inputs.read_text(f, SMALL) == "12345678\n" * 5
    f.write_text("12345678\n123456789\n")
    with pytest.raises(inputs.InputError, match=r"f.txt: line 2: 9 bytes: a line of a test file is at most 8 bytes"):
        inputs.read_text(f, SMALL)
    f.write_text("1\n" * 6)
    with pytest.raises(inputs.InputError, match="more than 5 lines: a test file has at most 5 lines"):
        inputs.read_text(f, SMALL)
    f.write_text("1\n" * 5 + "x")  # a sixth line without its newline counts
    with pytest.raises(inputs.InputError, match="more than 5 lines"):
        inputs.read_text(f, SMALL)


def test_a_file_that_says_it_is_empty_is_read_no_further_than_its_bound():
    """/proc files report 0 bytes and hold more: the read stops one byte past the bound."""
    with pytest.raises(inputs.InputError, match="more than 64 bytes: a test file is at most 64 bytes"):
        inputs.read_text("/proc/self/maps", SMALL)


def _verdict(call) -> str:
    """"ok", or what a refusal is about: "line N" (a line too long) or "lines" (too many)."""
    try:
        call()
    except inputs.InputError as exc:
        m = re.search(r": line (\d+): ", str(exc))
        return f"line {m.group(1)}" if m else "lines" if "lines:" in str(exc) else str(exc)
    return "ok"


@settings(max_examples=80, deadline=None, derandomize=True, database=None)
@given(lengths=st.lists(st.integers(0, 20), max_size=30), chunk=st.integers(1, 40), final_newline=st.booleans())
def test_scan_in_chunks_judges_lines_as_a_whole_read_does(tmp_path_factory, lengths, chunk, final_newline):
    kind = inputs.Kind("a test file", 10_000, 12, max_lines=20)
    text = "\n".join("x" * n for n in lengths) + ("\n" if final_newline and lengths else "")
    f = tmp_path_factory.mktemp("scan") / "f.txt"
    f.write_text(text)
    whole = _verdict(lambda: inputs.read_text(f, kind))
    got = {}

    def streamed():
        saved, inputs.CHUNK_BYTES = inputs.CHUNK_BYTES, chunk  # lines cut at every chunk's edge
        try:
            with inputs.open_regular(f, kind) as fh:
                got["digest"], got["lines"] = inputs.scan(fh, str(f), kind)
        finally:
            inputs.CHUNK_BYTES = saved

    assert _verdict(streamed) == whole
    if whole == "ok":
        assert got["digest"] == hashlib.sha256(text.encode()).hexdigest() and got["lines"] == len(text.splitlines())


def _lines_oracle(data: bytes, limit: int) -> tuple[list[str], bool]:
    """What bounded_lines must give: the lines up to the first refused one, and whether one was."""
    pieces = data.split(b"\n")
    if data.endswith(b"\n") or not data:
        pieces.pop()
    out = []
    for piece in pieces:
        if len(piece) > limit or b"\0" in piece:
            return out, True
        try:
            out.append(piece.decode().rstrip("\r"))
        except UnicodeDecodeError:
            return out, True
    return out, False


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(data=st.binary(max_size=400) | st.text(max_size=200).map(str.encode), limit=st.integers(1, 30))
@example(data=b"abc\nab\nabcd\n", limit=3)  # a line at the bound, then one past it
@example(data=b"abc", limit=3)  # at the bound, no newline
@example(data=b"ab\r\nc\xe9\n", limit=3)
def test_bounded_lines_gives_the_lines_within_the_bound_and_refuses_the_first_other(data, limit):
    got: list[str] = []
    refused = False
    try:
        for _, line in inputs.bounded_lines(io.BufferedReader(io.BytesIO(data)), limit):
            got.append(line)
    except inputs.InputError as exc:
        refused = True
        assert f"<stdin>: line {len(got) + 1}: " in str(exc)
    assert (got, refused) == _lines_oracle(data, limit)


def test_bounded_lines_never_reads_past_the_line_it_refuses():
    stream = io.BufferedReader(io.BytesIO(b"1\n" + b"x" * 100 + b"\n2\n"), buffer_size=8)
    lines = inputs.bounded_lines(stream, 10)
    assert next(lines) == (1, "1")
    with pytest.raises(inputs.InputError, match="line 2: more than 10 bytes"):
        next(lines)
    assert stream.tell() <= 2 + 11


def test_a_directory_field_is_a_directory_or_can_become_one(tmp_path):
    (tmp_path / "file").write_text("x")
    assert inputs.directory_problem(str(tmp_path)) is None
    assert inputs.directory_problem(str(tmp_path / "new" / "deeper")) is None
    assert inputs.directory_problem(str(tmp_path / "file")) == f"{tmp_path / 'file'} is a regular file, not a directory"
    under = inputs.directory_problem(str(tmp_path / "file" / "runs"))
    assert under == f"{tmp_path / 'file' / 'runs'}: cannot be created: {tmp_path / 'file'} is a regular file, not a " \
                    "directory"
    assert "/dev/null is a character device, not a directory" == inputs.directory_problem("/dev/null")
    os.mkfifo(tmp_path / "fifo")
    assert "a FIFO (named pipe), not a directory" in inputs.directory_problem(str(tmp_path / "fifo"))
    assert "NUL" in inputs.directory_problem("runs\0x")


@pytest.mark.parametrize("field", ["runs_dir", "profiles_dir"])
def test_the_daemon_config_refuses_a_runs_or_profiles_dir_that_is_no_directory(tmp_path, field):
    from pydantic import ValidationError

    assert getattr(DaemonConfig.model_validate({field: str(tmp_path / "runs")}), field) == str(tmp_path / "runs")
    for bad, needle in (("/dev/zero", "character device"), (str(tmp_path / "runs" / "x"), None)):
        if needle is None:
            (tmp_path / "runs").write_text("a file")
            needle = "cannot be created"
        with pytest.raises(ValidationError, match=needle):
            DaemonConfig.model_validate({field: bad})


def test_the_store_takes_a_fifo_for_its_active_file_as_no_choice_without_blocking(tmp_path):
    os.mkfifo(tmp_path / "active")  # a blocking open would wait here for a writer forever
    assert ProfileStore(tmp_path).active() is None


def test_load_yaml_builds_once_and_keeps_the_lines_and_the_resolvers():
    import yaml

    class Yaml12(yaml.SafeLoader):
        pass

    Yaml12.add_implicit_resolver("tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9]+[eE][-+]?[0-9]+$"),
                                 list("-+0123456789"))
    text = "a:\n  b: 1e3\n  c: [x, y]\n"
    data, node = inputs.load_yaml(text, "t.yaml")
    assert data == {"a": {"b": "1e3", "c": ["x", "y"]}}  # YAML 1.1: 1e3 is a string
    assert inputs.load_yaml(text, "t.yaml", resolvers_of=Yaml12)[0]["a"]["b"] == 1000.0
    assert line_index(node) == {("a",): 1, ("a", "b"): 2, ("a", "c"): 3, ("a", "c", "0"): 3, ("a", "c", "1"): 3}
    assert inputs.load_yaml("", "t.yaml") == (None, None)


def test_an_alias_shared_within_the_bound_is_read():
    text = "x: &x {a: 1, b: 2}\n" + "".join(f"y{i}: *x\n" for i in range(inputs.YAML_MAX_ALIASES))
    data, _ = inputs.load_yaml(text, "t.yaml")
    assert data["y0"] == {"a": 1, "b": 2} and len(data) == inputs.YAML_MAX_ALIASES + 1
    with pytest.raises(inputs.InputError, match=f"more than {inputs.YAML_MAX_ALIASES} aliases"):
        inputs.load_yaml(text + "z: *x\n", "t.yaml")
