"""Hostile input files (issue 27): every reader refuses them before it reads them, in one line that
names the file and the limit, within 1 s of CPU and with bounded memory; every CLI exits 2.

The catalogue is tests/faults/hostile.py (devices, FIFOs, directories, symlinks to them, sparse
2 GiB files, long lines, alias bombs, deep nesting, binary garbage, numbers at and beyond float
range), the bounds piezod/inputs.py (docs/safety.md#bounded-inputs). Three layers:

- in process, every file of the catalogue: the reader's own error, the CPU of the refusal
  (getrusage deltas) and its memory (tracemalloc's peak);
- real processes (piezod, piezoctl, piezocal), a selection of each kind: exit 2, one line on
  stderr naming the file and the limit, the child's peak RSS (wait4) under 300 MB and its CPU
  within 1 s of what the same CLI spends refusing a missing file (its start-up);
- properties (hypothesis, derandomized) of generated YAML and CSV against the readers.
"""

from __future__ import annotations

import math
import threading
import tracemalloc
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piezod import inputs

from . import hostile

REFUSAL_CPU_S = 1.0  # the refusal's own CPU, in process and beyond a CLI's start-up
PEAK_RSS_MB = 300.0  # a refusing CLI's peak resident set
TRACED_PEAK_MB = 64.0  # what a refusal allocates in process (tracemalloc)
SECRET_WORDS = ("Traceback", "Error:", ".py\", line")


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    return hostile.make_all(tmp_path_factory.mktemp("hostile"))


def refused_in_process(spec: hostile.Spec, path: Path) -> tuple[str, float, float]:
    """(message, CPU [s], traced peak [MB]) of the kind's reader refusing path; fails otherwise."""
    read, error = hostile.reader(spec.kind)
    c0 = hostile.cpu_s()
    with pytest.raises(error) as first:
        read(path)
    cpu = hostile.cpu_s() - c0
    tracemalloc.start()  # a second refusal, traced (tracing slows it: its CPU is not counted)
    try:
        with pytest.raises(error):
            read(path)
        peak_mb = tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()
    return str(first.value), cpu, peak_mb


@pytest.mark.parametrize("spec_id", list(hostile.BY_ID))
def test_the_reader_refuses_in_one_line_naming_the_file_and_the_limit(files, spec_id):
    spec = hostile.BY_ID[spec_id]
    path = files[spec_id]
    message, cpu, peak_mb = refused_in_process(spec, path)
    assert "\n" not in message, message
    if spec.names_file:
        assert message.startswith(str(path)), message
    for needle in spec.needles:
        assert needle in message, (needle, message)
    assert cpu < REFUSAL_CPU_S, f"{spec_id}: {cpu:.3f} s of CPU"
    assert peak_mb < TRACED_PEAK_MB, f"{spec_id}: {peak_mb:.1f} MB allocated"


def test_a_fifo_never_blocks_the_reader(files):
    """A FIFO with no writer: a reader that opened it blocking would hang right here (the test
    would time out); each kind's reader refuses it at once."""
    done = threading.Event()
    errors = []

    def read_all():
        try:
            for kind in hostile.KINDS:
                read, error = hostile.reader(kind)
                try:
                    read(files[f"{kind}-fifo"])
                except error as exc:
                    assert "FIFO" in str(exc)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)
        finally:
            done.set()

    t = threading.Thread(target=read_all, daemon=True)
    t.start()
    assert done.wait(30.0), "a reader blocked on a FIFO"
    assert not errors, errors


# -- real processes -------------------------------------------------------------------------------

# (kind, via, ids): a selection per CLI (each start costs a CLI's imports); the catalogue's every file
# is refused in process above
REAL = [
    ("config", "", [s.id for s in hostile.SPECS if s.kind == "config"]),
    ("profile", "batch", [s.id for s in hostile.SPECS if s.kind == "profile"]),  # piezocal check, all in one process
    ("profile", "daemon", ["profile-dev_zero", "profile-fifo", "profile-alias_bomb", "profile-huge_sparse_2GiB",
                           "profile-voltage_range_1e308"]),
    ("trajectory", "", ["trajectory-dev_zero", "trajectory-fifo", "trajectory-symlink_to_directory",
                        "trajectory-huge_sparse_2GiB", "trajectory-alias_bomb", "trajectory-binary_garbage",
                        "trajectory-json_of_empty_lists", "trajectory-csv_of_commas"]),
    ("trajectory", "simulate", ["trajectory-amplitude_1.0e308", "trajectory-amplitude_1.0e309",
                                "trajectory-amplitude_.nan", "trajectory-deep_flow"]),
    ("csv", "", ["csv-dev_zero", "csv-fifo", "csv-directory", "csv-huge_sparse_2GiB", "csv-long_line",
                 "csv-binary_garbage", "csv-one_row_too_many", "csv-voltage_1e300", "csv-voltage_1e309",
                 "csv-displacement_minus_inf"]),
]
WORKERS = 2  # the machine's cores are shared


def _batch(kind: str, via: str, ids: list[str], files: dict[str, Path], scratch: Path):
    """(the CLI refusing a missing file, its exit for each file). ``via == "batch"``: ``piezocal
    check`` takes every file in one process, and each exit is that process's, its stderr line that
    file's."""
    missing = scratch / f"missing-{kind}{hostile.EXT[kind]}"
    if via == "batch":
        base = hostile.run_measured(hostile.command(kind, missing, scratch))
        r = hostile.run_measured([*hostile.command(kind, files[ids[0]], scratch), *(str(files[i]) for i in ids[1:])])
        lines = r.stderr.strip().splitlines()
        return base, [hostile.Exit(r.code, "\n".join(ln for ln in lines if f"error: {files[i]}:" in ln), r.cpu_s,
                                   r.peak_rss_mb) for i in ids]
    argvs = [hostile.command(kind, missing, scratch, via)] + [hostile.command(kind, files[i], scratch, via)
                                                             for i in ids]
    with ThreadPoolExecutor(WORKERS) as pool:
        base, *exits = pool.map(hostile.run_measured, argvs)
    return base, exits


@pytest.mark.parametrize(("kind", "via", "ids"), REAL, ids=[f"{k}-{v or 'cli'}" for k, v, _ in REAL])
def test_the_cli_exits_2_in_one_line_with_bounded_cpu_and_memory(files, tmp_path, kind, via, ids):
    base, exits = _batch(kind, via, ids, files, tmp_path)
    assert base.code == 2 and "not found" in base.stderr, base
    problems = []
    for spec_id, r in zip(ids, exits, strict=True):
        spec, path = hostile.BY_ID[spec_id], files[spec_id]
        lines = r.stderr.strip().splitlines()
        why = []
        if r.code != 2:
            why.append(f"exit {r.code}")
        if len(lines) != 1:
            why.append(f"{len(lines)} lines on stderr")
        text = r.stderr.strip()
        if str(path) not in text:
            why.append("the file is not named")
        why += [f"no {n!r}" for n in spec.needles if n not in text]
        why += [f"{w!r} in the message" for w in SECRET_WORDS if w in text]
        if r.peak_rss_mb >= PEAK_RSS_MB:
            why.append(f"peak RSS {r.peak_rss_mb:.0f} MB")
        if r.cpu_s - base.cpu_s >= REFUSAL_CPU_S:
            why.append(f"{r.cpu_s:.2f} s of CPU against {base.cpu_s:.2f} s for a missing file")
        if why:
            problems.append(f"{spec_id}: {'; '.join(why)}: {text[-400:]!r}")
    worst = max(exits, key=lambda r: r.cpu_s)
    print(f"\n{kind}/{via or 'cli'}: {len(exits)} files, worst CPU {worst.cpu_s:.2f} s (missing file: "
          f"{base.cpu_s:.2f} s), worst peak RSS {max(r.peak_rss_mb for r in exits):.0f} MB")
    assert not problems, "\n".join(problems)


def test_piezoctl_stream_ends_a_hostile_source_with_a_hold(tmp_path, capsys):
    """A setpoint source is a stream (stdin, a pipe): no size bound, a line bound. /dev/zero (no
    newline ever), random bytes and a 5000-byte line end the stream at the line, with a hold and
    exit 2, having read at most one line's bound past the last good line."""
    import argparse

    from piezod.cli import piezoctl

    class Client:
        def __init__(self):
            self.calls = []

        def status(self):
            return {"axes": ["x"], "setpoint_nm": None}

        def stream(self):
            return {"ok": True}

        def setpoint(self, v):
            self.calls.append(("setpoint", v))

        def hold(self):
            self.calls.append(("hold",))
            return {"ok": True}

    long_line = tmp_path / "long.txt"
    long_line.write_text("1.0\n2.0\n" + "3" * 5000 + "\n4.0\n")
    garbage = tmp_path / "garbage.txt"
    garbage.write_bytes(b"1.0\n" + hostile.random.Random(hostile.SEED).randbytes(10_000))
    for source, needle in (("/dev/zero", f"at most {inputs.SETPOINT_LINE_BYTES} bytes"),
                           (str(long_line), f"line 3: more than {inputs.SETPOINT_LINE_BYTES} bytes"),
                           (str(garbage), "line 2")):
        c = Client()
        c0 = hostile.cpu_s()
        code = piezoctl.cmd_stream(c, argparse.Namespace(source=source, json=True))
        assert hostile.cpu_s() - c0 < REFUSAL_CPU_S
        err = capsys.readouterr().err.strip()
        assert code == piezoctl.EXIT_BAD_INPUT and "\n" not in err and needle in err and "the axis holds" in err, err
        assert c.calls[-1] == ("hold",), c.calls
        assert [v for k, *v in c.calls if k == "setpoint"] == ([] if source == "/dev/zero" else
                                                               [[1.0], [2.0]] if source == str(long_line) else [[1.0]])
    c = Client()
    assert piezoctl.cmd_stream(c, argparse.Namespace(source=str(tmp_path), json=True)) == piezoctl.EXIT_BAD_INPUT
    assert c.calls == []  # a directory: refused before the stream was started


# -- properties -------------------------------------------------------------------------------------

def expected_nodes(width: int, depth: int) -> int:
    """The nodes ``hostile.alias_bomb(width, depth)`` under ``driver_config`` holds, aliases expanded."""
    level = 1 + width  # a0: a sequence of width scalars
    total = 1 + 1 + 1 + level  # the root mapping, driver_config: its mapping, a0's key, a0
    for _ in range(depth):
        level = 1 + width * level
        total += 1 + level
    return total


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(width=st.integers(1, 12), depth=st.integers(0, 10))
def test_an_alias_tree_is_refused_exactly_when_its_expansion_passes_the_bound(tmp_path_factory, width, depth):
    from piezod.config import ConfigError, load_config

    path = tmp_path_factory.mktemp("bomb") / "c.yaml"
    path.write_text("driver_config:\n" + hostile.alias_bomb(width, depth))
    nodes, aliases = expected_nodes(width, depth), width * depth
    c0 = hostile.cpu_s()
    if nodes <= inputs.YAML_MAX_NODES and aliases <= inputs.YAML_MAX_ALIASES:
        cfg = load_config(path)
        assert len(cfg.driver_config) == depth + 1
    else:
        with pytest.raises(ConfigError) as err:
            load_config(path)
        assert f"more than {inputs.YAML_MAX_NODES} nodes" in str(err.value) or (
            f"more than {inputs.YAML_MAX_ALIASES} aliases" in str(err.value)), str(err.value)
    assert hostile.cpu_s() - c0 < REFUSAL_CPU_S


_yaml_pieces = st.sampled_from([
    "a: 1\n", "- x\n", "&a [1, 2]\n", "*a\n", "b: &b {c: *b}\n", "[" * 40, "]" * 40, "{", "}", ": ", "? ", "!!binary ",
    "!!python/object:os.system ", "'\n", '"', "\t", "\\x00", "1e309\n", ".nan\n", "9" * 5000 + "\n", "---\n", "...\n",
    "k: " + "v" * 70_000 + "\n", "  " * 40 + "deep: 1\n", "%YAML 1.1\n", "\ufeff", "\u2028",
])
yaml_texts = st.lists(_yaml_pieces | st.text(max_size=30), max_size=40).map("".join)


@settings(max_examples=150, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(text=yaml_texts, kind=st.sampled_from(["config", "profile", "trajectory"]))
def test_generated_yaml_is_read_or_refused_by_the_readers_own_error(tmp_path_factory, text, kind):
    path = tmp_path_factory.mktemp("y") / f"g{hostile.EXT[kind]}"
    path.write_bytes(text.encode("utf-8", errors="replace"))
    read, error = hostile.reader(kind)
    c0 = hostile.cpu_s()
    try:
        read(path)
    except error as exc:
        assert "\n" not in str(exc)
    assert hostile.cpu_s() - c0 < REFUSAL_CPU_S


_numbers = (st.floats(allow_nan=True, allow_infinity=True, width=64) | st.floats(-20.0, 20.0)
            | st.sampled_from([1e300, -1e308, 1e308, 5e-324, 1e4, 1e4 + 1e-9, 1e9, -1e9 - 1.0]))
_cells = _numbers.map(repr) | st.sampled_from(["", "x", "1e309", "-inf", "nan", "0x10", "1_0", " 1 ", "\x00"])


@settings(max_examples=150, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.lists(st.tuples(_cells, _cells, _cells), min_size=0, max_size=30), pad=st.integers(200, 260),
       header=st.sampled_from(["time,voltage,displacement", "time,voltage", "displacement,time,voltage", ""]))
def test_generated_csv_gives_finite_bounded_data_or_the_readers_error(tmp_path_factory, rows, pad, header):
    """Hostile rows among a good ramp: read_csv returns only finite values within their physical
    bounds, or refuses with DataError (never a numpy or a ZeroDivisionError)."""
    from piezod.identify.data import DataError, read_csv

    good = [(repr(i * 1e-3), repr(10.0 * math.sin(i / 9.0)), repr(50.0 * math.sin(i / 9.0 + 0.3))) for i in range(pad)]
    body = good[:pad // 2] + rows + [(repr(1.0 + float(t)), v, y) for t, v, y in good[pad // 2:]]
    path = tmp_path_factory.mktemp("c") / "g.csv"
    path.write_text("# generated\n" + header + "\n" + "".join(",".join(r) + "\n" for r in body), encoding="utf-8",
                    errors="replace")
    try:
        data = read_csv(path)
    except DataError as exc:
        assert str(exc).startswith(str(path)) and "\n" not in str(exc)
        return
    for arr, bound in ((data.t_s, inputs.MAX_TIME_S), (data.voltage_v, inputs.MAX_VOLTAGE_V),
                       (data.displacement_nm, inputs.MAX_DISPLACEMENT_NM)):
        assert np.isfinite(arr).all() and (np.abs(arr) <= bound).all()
    assert (np.diff(data.t_s) >= inputs.MIN_TIME_STEP_S).all()


@settings(max_examples=100, deadline=None, derandomize=True, database=None)
@given(data=st.binary(max_size=20_000), kind=st.sampled_from(list(hostile.KINDS)))
def test_random_bytes_are_read_or_refused_by_the_readers_own_error(tmp_path_factory, data, kind):
    path = tmp_path_factory.mktemp("b") / f"g{hostile.EXT[kind]}"
    path.write_bytes(data)
    read, error = hostile.reader(kind)
    try:
        read(path)
    except error:
        pass


def test_the_child_measure_counts_the_childs_own_cpu_and_memory(tmp_path):
    """run_measured reports what the child spent (a 200 MB allocation and half a second of work
    show up), not the parent's or the other children's."""
    import sys

    r = hostile.run_measured([sys.executable, "-c",
                              "import time, sys\nb = bytearray(200 * 2**20)\nb[::4096] = b'x' * len(b[::4096])\n"
                              "t = time.process_time()\nwhile time.process_time() - t < 0.5: pass\nsys.exit(2)"])
    assert r.code == 2 and 200 < r.peak_rss_mb < 300 and 0.5 <= r.cpu_s < 2.0
    small = hostile.run_measured([sys.executable, "-c", "import sys; sys.exit(2)"])
    assert small.code == 2 and small.peak_rss_mb < 100 and small.cpu_s < 0.5  # not the first child's figures
