"""Hostile input files: the catalogue tests/faults/test_hostile_files.py refuses and
tools/bench/bench_hostile.py (``make faults``) measures.

Four kinds of input (docs/safety.md#bounded-inputs): ``config`` (``piezod --config``),
``profile`` (``piezocal check``, a config's ``profile:``), ``trajectory`` (``piezoctl run``,
``piezocal simulate --trajectory``) and ``csv`` (``piezocal identify --data``). Each ``Spec``
makes one file (or names a device) in a scratch directory and says what the one-line refusal must
contain besides the file's name: the limit or the constraint. Everything is seeded; huge files are
sparse (``truncate``: no disk). Loaded by path from the bench, so it imports nothing of tests/."""

from __future__ import annotations

import math
import os
import random
import resource
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from piezod import inputs

BIN = Path(sys.executable).parent
PIEZOD, PIEZOCAL, PIEZOCTL = BIN / "piezod", BIN / "piezocal", BIN / "piezoctl"
LAB_PLATE = Path(__file__).resolve().parents[2] / "profiles" / "lab-plate.yaml"
KINDS = ("config", "profile", "trajectory", "csv")
GIB = 1024**3
SEED = 27

# the size bounds each kind is read with (piezod.inputs)
KIND_OF = {"config": inputs.CONFIG, "profile": inputs.PROFILE, "trajectory": inputs.TRAJECTORY_YAML,
           "csv": inputs.DATA_CSV}
EXT = {"config": ".yaml", "profile": ".yaml", "trajectory": ".yaml", "csv": ".csv"}


@dataclass(frozen=True)
class Spec:
    """kind, name; make(directory, stem) → the path; needles: what the refusal says besides the path."""

    kind: str
    name: str
    make: Callable[[Path, str], Path]
    needles: tuple[str, ...]
    names_file: bool = True  # False: a device limit, judged after the file was read (the CLI adds the file)

    @property
    def id(self) -> str:
        return f"{self.kind}-{self.name}"


# -- makers -------------------------------------------------------------------------------------

def _device(dev: str) -> Callable[[Path, str], Path]:
    return lambda d, stem: Path(dev)


def _fifo(ext: str) -> Callable[[Path, str], Path]:
    def make(d: Path, stem: str) -> Path:
        p = d / f"{stem}{ext}"
        os.mkfifo(p, 0o600)
        return p
    return make


def _directory(ext: str) -> Callable[[Path, str], Path]:
    def make(d: Path, stem: str) -> Path:
        p = d / f"{stem}{ext}"
        p.mkdir()
        return p
    return make


def _symlink(ext: str, target: Callable[[Path, str], Path]) -> Callable[[Path, str], Path]:
    def make(d: Path, stem: str) -> Path:
        p = d / f"{stem}{ext}"
        p.symlink_to(target(d, f"{stem}-target"))
        return p
    return make


def _sparse(ext: str, size: int) -> Callable[[Path, str], Path]:
    def make(d: Path, stem: str) -> Path:
        p = d / f"{stem}{ext}"
        with open(p, "wb") as fh:
            fh.truncate(size)  # a hole: no disk
        return p
    return make


def _bytes(ext: str, data: bytes | Callable[[], bytes]) -> Callable[[Path, str], Path]:
    def make(d: Path, stem: str) -> Path:
        p = d / f"{stem}{ext}"
        p.write_bytes(data() if callable(data) else data)
        return p
    return make


def _text(ext: str, text: str | Callable[[], str]) -> Callable[[Path, str], Path]:
    return _bytes(ext, lambda: (text() if callable(text) else text).encode())


def alias_bomb(width: int = 10, depth: int = 9, indent: str = "  ") -> str:
    """``width`` aliases of ``width`` aliases … ``depth`` levels: width**depth scalars once expanded."""
    lines = [f"{indent}a0: &a0 [" + ", ".join(["lol"] * width) + "]"]
    for i in range(1, depth + 1):
        lines.append(f"{indent}a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * width) + "]")
    return "\n".join(lines) + "\n"


def _deep_block(levels: int, indent: str = "  ") -> str:
    return "".join(indent * (i + 1) + f"k{i}:\n" for i in range(levels)) + indent * (levels + 1) + "x: 1\n"


def _random_bytes(n: int) -> Callable[[], bytes]:
    return lambda: random.Random(SEED).randbytes(n)


def _profile_with(**fields: str) -> Callable[[Path, str], Path]:
    def text() -> str:
        out = []
        for line in LAB_PLATE.read_text().splitlines():
            key = line.split(":", 1)[0]
            if key in fields:
                line = f"{key}: {fields[key]}"
            elif key.strip() in fields and line.startswith("  "):
                line = f"  {key.strip()}: {fields[key.strip()]}"
            out.append(line)
        return "\n".join(out) + "\n"
    return _text(".yaml", text)


def _csv_rows(n: int = 400, bad: str | None = None, at: int = 300) -> Callable[[Path, str], Path]:
    def text() -> str:
        rows = [f"{i * 1e-3:.6f},{10 * ((i % 100) / 50 - 1):.4f},{(i % 100) * 1.5:.4f}" for i in range(n)]
        if bad is not None:
            rows[at] = bad
        return "# hostile: numbers\ntime,voltage,displacement\n" + "\n".join(rows) + "\n"
    return _text(".csv", text)


def _generic(kind: str) -> list[Spec]:
    """Files any reader must refuse before it reads them, and garbage it must refuse as text."""
    ext, k = EXT[kind], KIND_OF[kind]
    regular = ("must be a regular file",)
    return [
        Spec(kind, "dev_zero", _device("/dev/zero"), ("character device",) + regular),
        Spec(kind, "dev_urandom", _device("/dev/urandom"), ("character device",) + regular),
        Spec(kind, "fifo", _fifo(ext), ("FIFO",) + regular),
        Spec(kind, "directory", _directory(ext), ("is a directory",) + regular),
        Spec(kind, "symlink_to_dev_zero", _symlink(ext, _device("/dev/zero")),
             ("character device", "symlink to /dev/zero") + regular),
        Spec(kind, "symlink_to_fifo", _symlink(ext, _fifo(".fifo")), ("FIFO", "symlink to") + regular),
        Spec(kind, "symlink_to_directory", _symlink(ext, _directory(".d")), ("is a directory", "symlink to") + regular),
        Spec(kind, "huge_sparse_2GiB", _sparse(ext, 2 * GIB), (f"{2 * GIB} bytes", f"at most {k.max_bytes} bytes")),
        Spec(kind, "one_byte_over", _sparse(ext, k.max_bytes + 1),
             (f"{k.max_bytes + 1} bytes", f"at most {k.max_bytes} bytes")),
        Spec(kind, "long_line", _text(ext, "#" * (k.max_line_bytes + 1) + "\n"),
             ("line 1", f"at most {k.max_line_bytes} bytes")),
        Spec(kind, "binary_garbage", _bytes(ext, _random_bytes(65536)), ("UTF-8 text",)),
        Spec(kind, "nul_bytes", _bytes(ext, b"\0" * 4096), ("NUL byte",)),
        Spec(kind, "latin1", _bytes(ext, b"# caf\xe9\n"), ("not UTF-8",)),
    ]


def _yaml(kind: str, root: str) -> list[Spec]:
    """YAML bombs, nested under ``root`` (a mapping field of the kind's schema)."""
    ext = EXT[kind]
    nodes, aliases, depth = inputs.YAML_MAX_NODES, inputs.YAML_MAX_ALIASES, inputs.YAML_MAX_DEPTH
    return [
        Spec(kind, "alias_bomb", _text(ext, f"{root}:\n" + alias_bomb()), (f"more than {nodes} nodes",)),
        Spec(kind, "many_aliases", _text(ext, f"{root}:\n  a: &a 1\n  b: [" + ", ".join(["*a"] * (aliases + 1))
                                         + "]\n"), (f"more than {aliases} aliases",)),
        Spec(kind, "recursive_alias", _text(ext, f"{root}: &r\n  self: *r\n"), ("contains itself",)),
        Spec(kind, "deep_block", _text(ext, f"{root}:\n" + _deep_block(depth + 8)), (f"more than {depth} deep",)),
        Spec(kind, "deep_flow", _text(ext, f"{root}: " + "[" * 5000 + "]" * 5000 + "\n"),
             (f"more than {depth} deep",)),
        Spec(kind, "integer_of_5000_digits", _text(ext, f"{root}: " + "9" * 5000 + "\n"), ("4300 digits",)),
        Spec(kind, "two_documents", _text(ext, f"{root}: 1\n---\n{root}: 2\n"), ("not valid YAML",)),
    ]


def specs() -> list[Spec]:
    out: list[Spec] = []
    for kind in KINDS:
        out += _generic(kind)
    out += _yaml("config", "driver_config") + _yaml("profile", "provenance") + _yaml("trajectory", "points")
    for v in ("1.0e308", "1.0e309", "-.inf", ".nan"):
        out.append(Spec("config", f"rate_hz_{v}", _text(".yaml", f"rate_hz: {v}\n"), ("rate_hz",)))
    out += [
        Spec("profile", "voltage_range_1e308", _profile_with(voltage_range_v="[-1.0e308, 1.0e308]"),
             ("voltage_range_v", f"at most {inputs.MAX_VOLTAGE_V:g} V")),
        Spec("profile", "voltage_range_1e309", _profile_with(voltage_range_v="[-1.0e309, 10.0]"),
             ("voltage_range_v", "finite")),
        Spec("profile", "k_nan", _profile_with(k=".nan"), ("bouc_wen.k",)),
        Spec("profile", "z_init_minus_inf", _profile_with(z_init="-.inf"), ("z_init", "finite")),
    ]
    for ext in (".json", ".csv"):  # JSON and CSV trajectories are bounded apart
        k = inputs.TRAJECTORY_JSON if ext == ".json" else inputs.TRAJECTORY_CSV
        for name, make in (("fifo", _fifo(ext)), ("huge_sparse_2GiB", _sparse(ext, 2 * GIB)),
                           ("symlink_to_dev_zero", _symlink(ext, _device("/dev/zero")))):
            base = next(s for s in _generic("trajectory") if s.name == name)
            needles = tuple(n.replace(str(inputs.TRAJECTORY_YAML.max_bytes), str(k.max_bytes)) for n in base.needles)
            out.append(Spec("trajectory", f"{name}{ext.replace('.', '_')}", make, needles))
    items = inputs.TRAJECTORY_JSON.max_items
    out += [
        Spec("trajectory", "json_of_empty_lists", _text(".json", lambda: "[" + "[]," * items + "[]]"),
             ("separators", f"at most {items}")),
        Spec("trajectory", "json_nested_100000_deep", _text(".json", "[" * 100_000 + "]" * 100_000),
             ("not valid JSON",)),
        Spec("trajectory", "csv_of_blank_lines", _text(".csv", "t_s,position_nm\n" + "\n" * 200_001),
             (f"more than {inputs.TRAJECTORY_CSV.max_lines} lines",)),
        Spec("trajectory", "csv_of_commas", _text(".csv", lambda: "t_s,position_nm\n" + ("1," * 2000 + "\n") * 600),
             ("separators", f"at most {inputs.TRAJECTORY_CSV.max_items}")),
    ]
    for v, needle in (("1.0e308", "limit"), ("1.0e309", "finite"), ("-.inf", "finite"), (".nan", "finite")):
        out.append(Spec("trajectory", f"amplitude_{v}", _text(".yaml", f"kind: sine\namplitude_nm: {v}\n"
                                                                       "frequency_hz: 10\nduration_s: 0.1\n"),
                        ("amplitude_nm", needle), names_file=v != "1.0e308"))
    rows = inputs.DATA_CSV_MAX_ROWS
    out += [
        Spec("csv", "lines_of_nothing", _bytes(".csv", b"\n" * (inputs.DATA_CSV.max_lines + 1)),
             (f"more than {inputs.DATA_CSV.max_lines} lines",)),
        Spec("csv", "one_row_too_many",
             _bytes(".csv", lambda: b"time,voltage,displacement\n" + b"0,0,0\n" * (rows + 1)),
             ("lines after the header", f"at most {rows} samples")),
        Spec("csv", "voltage_1e300", _csv_rows(bad="0.3,1e300,1"), ("voltage", f"at most {inputs.MAX_VOLTAGE_V:g} V")),
        Spec("csv", "voltage_1e308", _csv_rows(bad="0.3,1e308,1"), ("voltage", f"at most {inputs.MAX_VOLTAGE_V:g} V")),
        Spec("csv", "voltage_1e309", _csv_rows(bad="0.3,1e309,1"), ("voltage", "non-finite")),
        Spec("csv", "displacement_minus_inf", _csv_rows(bad="0.3,1,-inf"), ("displacement", "non-finite")),
        Spec("csv", "time_nan", _csv_rows(bad="nan,1,1"), ("time", "non-finite")),
        Spec("csv", "displacement_1e300", _csv_rows(bad="0.3,1,1e300"),
             ("displacement", f"at most {inputs.MAX_DISPLACEMENT_NM:g} nm")),
        Spec("csv", "time_1e308", _csv_rows(bad="1e308,1,1"), ("time", f"at most {inputs.MAX_TIME_S:g} s")),
        Spec("csv", "time_step_1e-12", _csv_rows(bad="0.298000000001,1,1", at=299),
             ("time", f"at least {inputs.MIN_TIME_STEP_S:g} s apart")),
    ]
    return out


SPECS = specs()
BY_ID = {s.id: s for s in SPECS}
assert len(BY_ID) == len(SPECS), "two specs share an id"


def make_all(d: Path, only: Sequence[str] | None = None) -> dict[str, Path]:
    """Every spec's file under d (only the ids in ``only`` if given): id → path."""
    d.mkdir(parents=True, exist_ok=True)
    return {s.id: s.make(d, s.id) for s in SPECS if only is None or s.id in only}


# -- in-process readers -------------------------------------------------------------------------

def reader(kind: str) -> tuple[Callable[[Path], object], type[Exception]]:
    """The in-process reader of a kind and the error it refuses with."""
    if kind == "config":
        from piezod.config import ConfigError, load_config
        return load_config, ConfigError
    if kind == "profile":
        from piezod.errors import ProfileError
        from piezod.model.profile import load_profile
        return load_profile, ProfileError
    if kind == "trajectory":
        from piezod.control.trajectory import TrajectoryError, load_trajectory, validate
        from piezod.model.profile import load_profile
        from piezod.runtime.lockstep import trajectory_limits

        limits = trajectory_limits(load_profile("lab-plate"), 1e-4)

        def load_and_validate(p: Path) -> object:
            return validate(load_trajectory(p), limits)  # what piezocal simulate does with a file
        return load_and_validate, TrajectoryError
    from piezod.identify.data import DataError, read_csv
    return read_csv, DataError


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# -- real processes -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Exit:
    """A child's exit: code, stderr text, CPU [s] (user + system, from wait4), peak RSS [MB]."""

    code: int
    stderr: str
    cpu_s: float
    peak_rss_mb: float


def _spawn(argv: Sequence[str], **kw) -> subprocess.Popen:
    try:  # tied to this process where the test harness offers it (nothing outlives the session)
        from piezod.testing import tied_popen
    except ImportError:
        return subprocess.Popen(argv, start_new_session=True, **kw)
    return tied_popen(argv, own_group=True, **kw)


# A forked child starts with its parent's peak RSS (Linux keeps the high-water mark across fork and
# exec), so a child of a 150 MB pytest would report at least 150 MB. The command runs instead as the
# child of this small launcher (about 10 MB), which reports that child's own rusage from wait4.
LAUNCHER = """import os, sys
out, argv = sys.argv[1], sys.argv[2:]
pid = os.fork()
if pid == 0:
    try:
        os.execv(argv[0], argv)
    finally:
        os._exit(127)
_, status, ru = os.wait4(pid, 0)
with open(out, "w") as fh:
    fh.write(f"{os.waitstatus_to_exitcode(status)} {ru.ru_utime + ru.ru_stime} {ru.ru_maxrss}")
"""


def run_measured(argv: Sequence[str], timeout_s: float = 60.0, cwd: Path | None = None) -> Exit:
    """Run argv to its end; its CPU and peak RSS from os.wait4 (that child's own rusage, through
    ``LAUNCHER``). A command still running after timeout_s is killed with its process group (and
    reported with code -9)."""
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    with tempfile.TemporaryDirectory(prefix="pzd-measure-") as tmp:
        figures, err_path = Path(tmp) / "rusage", Path(tmp) / "stderr"
        with open(err_path, "wb") as err:
            p = _spawn([sys.executable, "-I", "-S", "-c", LAUNCHER, str(figures), *map(str, argv)],
                       stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, env=env, cwd=cwd)
        def kill() -> None:
            try:
                os.killpg(p.pid, 9)
            except ProcessLookupError:  # it ended meanwhile
                pass

        timer = threading.Timer(timeout_s, kill)
        timer.start()
        try:
            p.wait()
        finally:
            timer.cancel()
        text = err_path.read_text(encoding="utf-8", errors="replace")
        if not figures.exists():  # killed
            return Exit(-9, text, math.inf, math.inf)
        code, cpu, maxrss_kb = figures.read_text().split()
    return Exit(int(code), text, float(cpu), int(maxrss_kb) / 1024.0)  # ru_maxrss: kB on Linux


def piezod_config_with_profile(d: Path, profile: Path, stem: str) -> Path:
    """A daemon config whose ``profile:`` is the file (runs under d: nothing else is touched)."""
    cfg = d / f"{stem}-daemon.yaml"
    cfg.write_text(f"axis: hostile\nprofile: {str(profile)!r}\nruns_dir: {str(d / 'runs')!r}\n"
                   "zenoh: {listen: ['tcp/127.0.0.1:1']}\n")
    return cfg


def command(kind: str, path: Path, d: Path, via: str = "") -> list[str]:
    """The CLI that reads a file of the kind (``via``: "daemon" for a profile through a config,
    "simulate" for a trajectory through piezocal simulate)."""
    if kind == "config":
        return [str(PIEZOD), "--config", str(path)]
    if kind == "profile":
        if via == "daemon":
            return [str(PIEZOD), "--config", str(piezod_config_with_profile(d, path, path.name))]
        return [str(PIEZOCAL), "check", str(path)]
    if kind == "trajectory":
        if via == "simulate":
            return [str(PIEZOCAL), "simulate", "--trajectory", str(path)]
        return [str(PIEZOCTL), "--axis", "hostile", "run", str(path)]
    return [str(PIEZOCAL), "identify", "--data", str(path), "--out", str(d / "never-written.yaml")]
