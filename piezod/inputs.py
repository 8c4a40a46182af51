"""Input files, bounded before they are read (docs/safety.md#bounded-inputs).

Every file piezod reads on a user's word — the daemon's configuration, a profile, a driver
configuration, a trajectory, identification data — goes through here, so that a wrong path or a
hostile file ends in one line that names the file and the limit, never in a hang, a memory
blow-up or a traceback:

- ``open_regular(path, kind)``: the path must name a regular file (a device, a FIFO, a socket or a
  directory is refused, through symlinks too, without being opened; the file is then opened with
  ``O_NONBLOCK`` and its descriptor checked again), at most ``kind.max_bytes`` long.
- ``read_text(path, kind)``: its text, read in full only up to the cap: no NUL byte (binary
  data), UTF-8, no line longer than ``kind.max_line_bytes``, at most ``kind.max_lines`` lines
  and ``kind.max_items`` separators (a CSV's commas: the fields a parser would build).
- ``scan(fh, kind)``: the same checks over an open file in chunks, for files read as a stream
  (identification data); returns the SHA-256 and the line count.
- ``load_yaml(text, path)``: YAML whose events are counted before anything is built: aliases,
  nesting depth, and nodes with every alias expanded (an alias bomb is refused after fewer
  than a hundred events, in about a millisecond); then composed and constructed once, with libyaml where it
  is installed. Returns the data and the composed root node (for line numbers).
- ``load_json(text, path)``: JSON, its errors named (its ``,[{`` counted by ``read_text``).
- ``bounded_lines(stream, max_line_bytes)``: the lines of a stream (stdin, a pipe) that is read
  as it comes, each at most so long and UTF-8.

Errors are raised as ``make_error(path, message)`` (and ``line=`` for YAML events), so each
reader keeps its own error class; the default is ``InputError``.

The physical bounds of numbers read from files are here too (``MAX_VOLTAGE_V`` and kin): a
value beyond them is not a measurement, and would overflow the model.
"""

from __future__ import annotations

import codecs
import hashlib
import json
import os
import stat
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import yaml

from piezod.errors import PiezodError

KIB = 1024
MIB = 1024 * KIB

# YAML: what a hand-written or generated configuration never needs
YAML_MAX_ALIASES = 100  # alias events (``*name``) in one file
YAML_MAX_DEPTH = 32  # nested collections
YAML_MAX_NODES = 50_000  # scalars and collections, every alias counted as the nodes it stands for

# numbers read from files: beyond these a value is no measurement of a piezo stage
MAX_VOLTAGE_V = 10_000.0  # |V|: the highest-voltage piezo amplifiers give a few kV
MAX_DISPLACEMENT_NM = 1e9  # |y|: 1 m; a piezo stage travels micrometres to millimetres
MAX_TIME_S = 1e9  # |t|: 31 years of samples
MIN_TIME_STEP_S = 1e-10  # samples closer than 0.1 ns: no sensor on a piezo rig (collect writes 1 ns steps)

CHUNK_BYTES = MIB


@dataclass(frozen=True)
class Kind:
    """The bounds of one kind of input file. what: how messages name it ("a config file");
    max_items: at most so many of the characters ``item_chars`` (a CSV's commas, a JSON file's
    ``,[{``): an upper bound on the values a parser would build."""

    what: str
    max_bytes: int
    max_line_bytes: int
    max_lines: int | None = None
    max_items: int | None = None
    item_chars: str = ""


YAML = Kind("a YAML file", MIB, 64 * KIB)
CONFIG = Kind("a config file", MIB, 64 * KIB)
PROFILE = Kind("a profile", MIB, 64 * KIB)
DRIVER_CONFIG = Kind("a driver config", MIB, 64 * KIB)
ZENOH_CONFIG = Kind("a Zenoh config", MIB, 64 * KIB)  # checked before zenoh reads it whole
STORE_ACTIVE = Kind("the store's active file", 4 * KIB, 4 * KIB)
TRAJECTORY_YAML = Kind("a YAML trajectory file", MIB, 64 * KIB)
TRAJECTORY_JSON = Kind("a JSON trajectory file", 16 * MIB, 16 * MIB,  # JSON is often one line
                       max_items=1_000_000, item_chars=",[{")
TRAJECTORY_CSV = Kind("a CSV trajectory file", 16 * MIB, 4 * KIB,  # a table: 100 000 points of up to 8 axes
                      max_lines=200_000, max_items=1_000_000, item_chars=",")
DATA_CSV = Kind("a data file", 64 * MIB, 8 * KIB, max_lines=1_001_000)  # 1 000 000 samples, 1000 comment lines
DATA_CSV_MAX_ROWS = 1_000_000
SETPOINT_LINE_BYTES = 4 * KIB  # one line of piezoctl stream: a few numbers


class InputError(PiezodError, ValueError):
    """An input file that cannot be used; names the file (and the line where known)."""

    def __init__(self, path: str, message: str, *, field: str | None = None, line: int | None = None) -> None:
        self.path, self.field, self.line = path, field, line
        where = path if line is None else f"{path}:{line}"
        super().__init__(f"{where}: {message if field is None else f'{field}: {message}'}")


MakeError = Callable[..., Exception]

_TYPES = ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"))


def file_type(mode: int) -> str:
    """What a file is, in words ("a character device")."""
    for test, words in _TYPES:
        if test(mode):
            return words
    return "not a regular file"


def directory_problem(path: str) -> str | None:
    """Why ``path`` can neither be nor become a directory piezod writes in (a file, a device, under
    a file, not writable), naming the path; or None. Nothing is created."""
    if "\0" in path:
        return f"{path!r}: a NUL character in the path"
    full = probe = os.path.abspath(path)
    while True:
        try:
            st = os.stat(probe)
        except (FileNotFoundError, NotADirectoryError):
            parent = os.path.dirname(probe)
            if parent == probe:
                return f"{path}: cannot be created: {probe} does not exist"
            probe = parent
            continue
        except OSError as exc:
            return f"{path}: cannot be used: {probe}: {exc.strerror}"
        if not stat.S_ISDIR(st.st_mode):
            what = f"{probe} is {file_type(st.st_mode)}, not a directory"
            return what if probe == full else f"{path}: cannot be created: {what}"
        if probe != full and not os.access(probe, os.W_OK | os.X_OK):
            return f"{path}: cannot be created: {probe} is not writable"
        return None


def _not_regular(path: str, mode: int, kind: Kind, make_error: MakeError) -> Exception:
    via = ""
    if os.path.islink(path):
        via = f" (a symlink to {os.path.realpath(path)})"
    what = "a directory, not a file" if stat.S_ISDIR(mode) else f"{file_type(mode)}, not a regular file"
    return make_error(path, f"is {what}{via}: {kind.what} must be a regular file")


def _too_big(path: str, size: int | str, kind: Kind, make_error: MakeError) -> Exception:
    return make_error(path, f"{size} bytes: {kind.what} is at most {kind.max_bytes} bytes")


def open_regular(path: str | Path, kind: Kind, make_error: MakeError = InputError) -> IO[bytes]:
    """The file opened for reading (binary), after it proved to be a regular file of at most
    ``kind.max_bytes`` bytes; anything else is ``make_error(path, why)``. The path is stat'ed
    first (a device is never opened: opening some has effects), then opened with O_NONBLOCK (a
    FIFO swapped in meanwhile cannot block) and the descriptor checked again."""
    src = str(path)
    try:
        st = os.stat(src)
    except FileNotFoundError:
        raise make_error(src, "file not found") from None
    except NotADirectoryError:
        raise make_error(src, "file not found (a part of the path is not a directory)") from None
    except (OSError, ValueError) as exc:  # ELOOP, EACCES on a parent, a NUL in the path
        raise make_error(src, f"cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise _not_regular(src, st.st_mode, kind, make_error)
    if st.st_size > kind.max_bytes:
        raise _too_big(src, st.st_size, kind, make_error)
    try:
        fd = os.open(src, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise make_error(src, "file not found") from None
    except OSError as exc:
        raise make_error(src, f"cannot be read: {exc.strerror}") from None
    try:
        fst = os.fstat(fd)
        if not stat.S_ISREG(fst.st_mode):
            raise _not_regular(src, fst.st_mode, kind, make_error)
        if fst.st_size > kind.max_bytes:
            raise _too_big(src, fst.st_size, kind, make_error)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def _no_nul(data: bytes, src: str, kind: Kind, make_error: MakeError, offset: int = 0) -> None:
    nul = data.find(b"\0")
    if nul >= 0:
        raise make_error(src, f"binary data (a NUL byte at offset {offset + nul}): {kind.what} is UTF-8 text")


def _utf8_error(exc: UnicodeDecodeError, src: str, kind: Kind, make_error: MakeError, offset: int = 0) -> Exception:
    bad = exc.object[exc.start:exc.start + 1]
    return make_error(src, f"cannot be read: not UTF-8 (byte 0x{bad.hex()} at offset {offset + exc.start}): "
                           f"{kind.what} is UTF-8 text")


def _line_error(src: str, line: int, length: int | str, kind: Kind, make_error: MakeError) -> Exception:
    return make_error(src, f"line {line}: {length} bytes: a line of {kind.what} is at most {kind.max_line_bytes} bytes")


def _lines_error(src: str, kind: Kind, make_error: MakeError) -> Exception:
    return make_error(src, f"more than {kind.max_lines} lines: {kind.what} has at most {kind.max_lines} lines")


class _LineCheck:
    """The line bounds over data seen in chunks: the longest line and the line count so far."""

    def __init__(self, src: str, kind: Kind, make_error: MakeError) -> None:
        self.src, self.kind, self.make_error = src, kind, make_error
        self.lines = 0  # complete lines (newlines) so far
        self.run = 0  # bytes of the current, unfinished line

    def feed(self, chunk: bytes) -> None:
        kind = self.kind
        newlines = chunk.count(b"\n")
        if kind.max_lines is not None and self.lines + newlines > kind.max_lines:
            raise _lines_error(self.src, kind, self.make_error)
        if not newlines:
            self.run += len(chunk)
        elif self.run + len(chunk) <= kind.max_line_bytes:  # no line in here can be too long
            self.lines += newlines
            self.run = len(chunk) - chunk.rindex(b"\n") - 1
        else:
            parts = chunk.split(b"\n")
            lengths = [self.run + len(parts[0]), *map(len, parts[1:-1])]
            if max(lengths) > kind.max_line_bytes:
                i = next(i for i, n in enumerate(lengths) if n > kind.max_line_bytes)
                raise _line_error(self.src, self.lines + i + 1, lengths[i], kind, self.make_error)
            self.lines += newlines
            self.run = len(parts[-1])
        if self.run > kind.max_line_bytes:  # the line goes on: its length is not known yet
            raise _line_error(self.src, self.lines + 1, f"more than {kind.max_line_bytes}", kind, self.make_error)

    def finish(self) -> int:
        """The line count (a last line without its newline counted)."""
        total = self.lines + (self.run > 0)
        if self.kind.max_lines is not None and total > self.kind.max_lines:
            raise _lines_error(self.src, self.kind, self.make_error)
        return total


def read_text(path: str | Path, kind: Kind, make_error: MakeError = InputError) -> str:
    """The file's text, after ``open_regular``: at most ``kind.max_bytes`` bytes read (a file that
    grows meanwhile is refused too), no NUL byte, UTF-8, every line within ``kind.max_line_bytes``
    and at most ``kind.max_lines`` lines."""
    src = str(path)
    with open_regular(src, kind, make_error) as fh:
        try:
            data = fh.read(kind.max_bytes + 1)
        except OSError as exc:
            raise make_error(src, f"cannot be read: {exc.strerror}") from None
    if len(data) > kind.max_bytes:
        raise _too_big(src, f"more than {kind.max_bytes}", kind, make_error)
    _no_nul(data, src, kind, make_error)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _utf8_error(exc, src, kind, make_error) from None
    lines = _LineCheck(src, kind, make_error)
    lines.feed(data)
    lines.finish()
    if kind.max_items is not None:
        items = sum(data.count(c.encode()) for c in kind.item_chars)
        if items > kind.max_items:
            chars = " ".join(kind.item_chars)
            raise make_error(src, f"{items} separators ({chars}): {kind.what} holds at most {kind.max_items}")
    return text


def scan(fh: IO[bytes], src: str, kind: Kind, make_error: MakeError = InputError) -> tuple[str, int]:
    """One pass over an open file (``open_regular``) in chunks of 1 MiB, then back to its start:
    the checks of ``read_text`` without holding the file. Returns (SHA-256 hex, line count)."""
    digest = hashlib.sha256()
    decoder = codecs.getincrementaldecoder("utf-8")()
    lines = _LineCheck(src, kind, make_error)
    offset = 0
    while chunk := fh.read(CHUNK_BYTES):
        if offset + len(chunk) > kind.max_bytes:
            raise _too_big(src, f"more than {kind.max_bytes}", kind, make_error)
        _no_nul(chunk, src, kind, make_error, offset)
        try:
            decoder.decode(chunk)
        except UnicodeDecodeError as exc:
            # the decoder may hold back up to 3 bytes of the chunk before: the offset is close enough
            raise _utf8_error(exc, src, kind, make_error, offset) from None
        lines.feed(chunk)
        digest.update(chunk)
        offset += len(chunk)
    try:
        decoder.decode(b"", final=True)
    except UnicodeDecodeError as exc:
        raise _utf8_error(exc, src, kind, make_error, offset) from None
    fh.seek(0)
    return digest.hexdigest(), lines.finish()


def bounded_lines(stream: IO[bytes], max_line_bytes: int, src: str = "<stdin>",
                  make_error: MakeError = InputError) -> Iterator[tuple[int, str]]:
    """(number, text) of each line of a binary stream read as it comes (stdin, a pipe, a FIFO),
    the newline removed; a line longer than ``max_line_bytes``, a NUL byte or bytes that are not
    UTF-8 end it with ``make_error(src, why)``. Never holds more than one line."""
    number = 0
    while True:
        raw = stream.readline(max_line_bytes + 1)
        if not raw:
            return
        number += 1
        if len(raw) > max_line_bytes and not raw.endswith(b"\n"):
            raise make_error(src, f"line {number}: more than {max_line_bytes} bytes: a line is at most "
                                  f"{max_line_bytes} bytes")
        if b"\0" in raw:
            raise make_error(src, f"line {number}: binary data (a NUL byte): a line is UTF-8 text")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            bad = raw[exc.start:exc.start + 1].hex()
            raise make_error(src, f"line {number}: not UTF-8 (byte 0x{bad} at offset {exc.start} of the line): "
                                  "a line is UTF-8 text") from None
        yield number, text.rstrip("\r\n")


# -- YAML -------------------------------------------------------------------------------------

_C = getattr(yaml, "CSafeLoader", None)  # libyaml's parser, about 10 times faster (PyYAML wheels ship it)
_LOADERS: dict[type | None, type] = {}


def _loader(resolvers_of: type[yaml.SafeLoader] | None) -> type:
    """A safe loader class: libyaml's parser where installed, with the implicit resolvers (how a
    plain scalar is typed) of ``resolvers_of`` (a yaml.SafeLoader subclass) if given."""
    if resolvers_of not in _LOADERS:
        base = _C or yaml.SafeLoader
        if resolvers_of is None:
            _LOADERS[None] = base
        else:
            _LOADERS[resolvers_of] = type(f"Bounded{resolvers_of.__name__}", (base,),
                                          {"yaml_implicit_resolvers": resolvers_of.yaml_implicit_resolvers})
    return _LOADERS[resolvers_of]


def _yaml_error(exc: yaml.YAMLError, path: str, make_error: MakeError) -> Exception:
    mark = getattr(exc, "problem_mark", None)
    problem = " ".join((getattr(exc, "problem", None) or str(exc)).split())  # one line, whatever the parser says
    line = None if mark is None else mark.line + 1
    if "maximum nesting depth" in problem:  # libyaml's own bound (1000), met while it scans ahead
        return make_error(path, f"nested more than {YAML_MAX_DEPTH} deep: a YAML file nests at most {YAML_MAX_DEPTH} "
                                "levels", line=line)
    return make_error(path, f"not valid YAML: {problem}", line=line)


def check_yaml_events(text: str, path: str, make_error: MakeError = InputError, loader: type | None = None) -> int:
    """Count the YAML's events before anything is composed: at most ``YAML_MAX_ALIASES`` aliases,
    nesting at most ``YAML_MAX_DEPTH`` deep, at most ``YAML_MAX_NODES`` nodes with each alias
    counted as the nodes its anchor holds (so ten aliases of ten aliases of ... are refused as
    soon as their expansion passes the bound, long before anything is built); an alias to an
    anchor still open (a structure that contains itself) is refused. Returns the node count."""
    sizes: dict[str, int] = {}  # anchor → nodes under it, once its node is complete
    open_: list[tuple[str | None, int]] = []  # the collections open: (anchor, nodes before it)
    nodes = aliases = 0

    def line(ev) -> int | None:
        return None if ev.start_mark is None else ev.start_mark.line + 1

    try:
        for ev in yaml.parse(text, Loader=loader or _loader(None)):
            if isinstance(ev, yaml.AliasEvent):
                aliases += 1
                if aliases > YAML_MAX_ALIASES:
                    raise make_error(path, f"more than {YAML_MAX_ALIASES} aliases: a YAML file holds at most "
                                           f"{YAML_MAX_ALIASES}", line=line(ev))
                if ev.anchor not in sizes:
                    if any(a == ev.anchor for a, _ in open_):
                        raise make_error(path, f"alias *{ev.anchor} inside its own anchor: a structure that contains "
                                               "itself", line=line(ev))
                    raise make_error(path, f"not valid YAML: found undefined alias *{ev.anchor}", line=line(ev))
                nodes += sizes[ev.anchor]
            elif isinstance(ev, yaml.ScalarEvent):
                nodes += 1
                if ev.anchor is not None:
                    sizes[ev.anchor] = 1
            elif isinstance(ev, yaml.CollectionStartEvent):
                nodes += 1
                open_.append((ev.anchor, nodes - 1))
                if len(open_) > YAML_MAX_DEPTH:
                    raise make_error(path, f"nested more than {YAML_MAX_DEPTH} deep: a YAML file nests at most "
                                           f"{YAML_MAX_DEPTH} levels", line=line(ev))
            elif isinstance(ev, yaml.CollectionEndEvent):
                anchor, before = open_.pop()
                if anchor is not None:
                    sizes[anchor] = nodes - before
            else:
                continue
            if nodes > YAML_MAX_NODES:
                raise make_error(path, f"more than {YAML_MAX_NODES} nodes (each alias counted as what it stands for): "
                                       f"a YAML file holds at most {YAML_MAX_NODES}", line=line(ev))
    except yaml.YAMLError as exc:
        raise _yaml_error(exc, path, make_error) from None
    return nodes


def load_yaml(text: str, path: str, make_error: MakeError = InputError,
              resolvers_of: type[yaml.SafeLoader] | None = None) -> tuple[Any, yaml.Node | None]:
    """(data, root node) of a single YAML document, after ``check_yaml_events``; the node gives
    the lines of keys (``piezod.yamlfile.line_index``). An empty document is (None, None).
    resolvers_of: a yaml.SafeLoader subclass whose implicit resolvers type the plain scalars."""
    cls = _loader(resolvers_of)
    check_yaml_events(text, path, make_error, cls)
    loader = cls(text)
    try:
        node = loader.get_single_node()
        data = None if node is None else loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise _yaml_error(exc, path, make_error) from None
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:  # a 5000-digit integer, a bad date
        raise make_error(path, f"not valid YAML: {str(exc).split(';')[0][:200]}") from None
    finally:
        loader.dispose()
    return data, node


def load_json(text: str, path: str, make_error: MakeError = InputError) -> Any:
    """JSON text (read by ``read_text`` with a kind that counts ``,[{``, so that no file of empty
    lists fills the memory); errors name the file."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise make_error(path, f"not valid JSON: {exc}") from None
    except RecursionError:  # nested thousands deep
        raise make_error(path, "not valid JSON: nested deeper than the parser goes") from None
    except ValueError as exc:  # an integer beyond 4300 digits
        raise make_error(path, f"not valid JSON: {str(exc).split(';')[0][:200]}") from None
