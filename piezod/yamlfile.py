"""YAML files validated by pydantic models, with errors that name the file, the line and the field.

Shared by device profiles, the daemon's configuration and driver configurations:
``parse_yaml(text, path, Model, make_error)`` loads the text, validates it, and on failure raises
``make_error(path, message, field=..., line=...)`` for the most useful of pydantic's errors (an
unknown key first: it is most often a typo of the key that is then reported missing).
``read_text`` reads a file with the same kind of error; ``load_mapping`` reads a YAML file that
must hold a mapping, for configurations the reader does not validate itself (a driver's). Files
and YAML are bounded before they are read or built (``piezod.inputs``): a regular file of at
most 1 MiB, a YAML document of at most 100 aliases, 32 levels and 50 000 nodes.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError
from pydantic_core import ErrorDetails

from piezod import inputs
from piezod.errors import PiezodError

M = TypeVar("M", bound=BaseModel)


class YamlFileError(PiezodError, ValueError):
    """A YAML file that cannot be used; names the file, and the line and field where known."""

    def __init__(self, path: str, message: str, *, field: str | None = None, line: int | None = None) -> None:
        self.path, self.field, self.line = path, field, line
        where = path if line is None else f"{path}:{line}"
        super().__init__(f"{where}: {message if field is None else f'{field}: {message}'}")


def read_text(path: str | Path, make_error: Callable[..., Exception] = YamlFileError,
              kind: inputs.Kind = inputs.YAML) -> str:
    """The file's text (UTF-8), or ``make_error(path, what)`` when it is missing, not a regular
    file (a directory, a device, a FIFO), larger than ``kind`` allows, binary or not UTF-8
    (``piezod.inputs.read_text``: checked before it is read)."""
    return inputs.read_text(path, kind, make_error)


def load_mapping(path: str | Path, make_error: Callable[..., Exception] = YamlFileError,
                 kind: inputs.Kind = inputs.DRIVER_CONFIG) -> dict[str, Any]:
    """A YAML file holding a mapping (an empty file is {}); errors name the file and the line."""
    text = read_text(path, make_error, kind)
    data, _ = _load(text, str(path), make_error)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise make_error(str(path), f"a YAML mapping is needed, got {type(data).__name__}")
    return data


def _load(text: str, path: str, make_error: Callable[..., Exception]) -> tuple[Any, yaml.Node | None]:
    """(data, root node): ``piezod.inputs.load_yaml``, its aliases, depth and nodes bounded
    before anything is built."""
    return inputs.load_yaml(text, path, make_error)


def line_index(text: str | yaml.Node | None) -> dict[tuple[str, ...], int]:
    """Map each mapping key path of a YAML document (its text, or its composed root node) to its
    1-based line."""
    lines: dict[tuple[str, ...], int] = {}

    def walk(node, prefix: tuple[str, ...]) -> None:
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                path = prefix + (str(key.value),)
                lines[path] = key.start_mark.line + 1
                walk(value, path)
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                lines[prefix + (str(i),)] = item.start_mark.line + 1
                walk(item, prefix + (str(i),))

    if isinstance(text, str):
        try:
            _, text = inputs.load_yaml(text, "<text>")
        except inputs.InputError:
            return lines
    walk(text, ())
    return lines


def line_of(lines: dict[tuple[str, ...], int], loc: tuple[str, ...]) -> int | None:
    """The line of the deepest existing prefix of loc."""
    for end in range(len(loc), 0, -1):
        if loc[:end] in lines:
            return lines[loc[:end]]
    return None


def _known_keys(root: type[BaseModel], loc: tuple[str, ...]) -> list[str]:
    model: type[BaseModel] = root
    for part in loc[:-1]:
        field = model.model_fields.get(part)
        ann = None if field is None else field.annotation
        if not (isinstance(ann, type) and issubclass(ann, BaseModel)):
            return []
        model = ann
    return list(model.model_fields)


def message(err: Mapping[str, Any], loc: tuple[str, ...], root: type[BaseModel]) -> str:
    """A pydantic error as a sentence a lab engineer can act on."""
    if err["type"] == "missing":
        return "required field is missing"
    if err["type"] == "extra_forbidden":
        known = _known_keys(root, loc)
        close = difflib.get_close_matches(loc[-1], known, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        return f"unknown field{hint}; known: {', '.join(known)}" if known else "unknown field"
    return err["msg"].removeprefix("Value error, ")


def first_error(exc: ValidationError) -> tuple[ErrorDetails, tuple[str, ...]]:
    order = {"extra_forbidden": 0, "missing": 2}
    err = min(exc.errors(), key=lambda e: order.get(e["type"], 1))
    return err, tuple(str(p) for p in err["loc"])


def parse_yaml(text: str, path: str, model: type[M], make_error: Callable[..., Exception],
               empty_ok: bool = False) -> tuple[M, dict[tuple[str, ...], int]]:
    """Validate YAML text against model; returns (instance, line index)."""
    data, node = _load(text, path, make_error)
    if data is None and empty_ok:
        data = {}
    if not isinstance(data, dict):
        raise make_error(path, f"a YAML mapping is needed, got {type(data).__name__}")
    lines = line_index(node)
    try:
        return model.model_validate(data), lines
    except ValidationError as exc:
        err, loc = first_error(exc)
        raise make_error(path, message(err, loc, model), field=".".join(loc), line=line_of(lines, loc)) from None
