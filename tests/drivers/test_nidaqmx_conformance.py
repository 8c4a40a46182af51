"""The fake nidaqmx (tests/fakes/nidaqmx) held to the real package (nidaqmx 1.7.0, in the dev
extra), so that what the driver's tests run against is what the driver meets on a lab PC; and the
driver's own calls into nidaqmx held to the real package directly
(docs/nidaqmx.md#tests-the-fake-and-the-conformance-test-that-holds-it-to-the-real-package).

Importing both side by side: both are the top-level package ``nidaqmx`` and each imports itself
by that name (``from nidaqmx.errors import DaqError``), so neither can be loaded under another
name without rewriting its imports. Instead each tree is imported in turn under its own name —
sys.modules emptied of ``nidaqmx*``, sys.path with tests/fakes first (the fake) or without it (the
real) — its module objects are kept, and sys.modules and sys.path are restored. A module reaches
the rest of its tree through the module objects its imports bound at import time, so the two
trees stay apart. Nothing here calls into the real package (it would need NI's runtime); the fake
is instantiated only to check that its objects keep their state private.

"Conforms" means, for the fake:

* Names: every public name a fake module defines (a class, function, submodule or value) is the
  real module's too, unless the fake module lists it in ``FAKE_ONLY`` (its test knobs and the
  simulated hardware); a FAKE_ONLY name must exist in the fake and must not exist in the real.
* Classes: each fake class is compared with the real class it stands for — the one at the same
  module and name, or, for a class the real package builds itself (a task's channel collections,
  timing, triggers; a system's devices), the class the real property returns (its return
  annotation, else the class of that name in the property's module), named as the fake's without
  its leading underscore. Every class the fake defines is compared or FAKE_ONLY.
* Members: every method and property a fake class defines (dunders included, private ``_x``
  helpers not) exists on the real class as the same kind (function, staticmethod, property; a
  fake setter needs a real one). Signatures are *equal*: the same parameters in the same order,
  of the same kinds, with the same defaults (an enum default by its class, member and value; a
  sentinel by its class name). The fake may define fewer members than the real, never others.
  Constructors are compared too, except where the real ``__init__`` takes the package's
  ``interpreter`` (objects only the package builds).
* Enums: the same members with the same values; ``DAQmxErrors`` is a subset (the fake names only
  the codes it raises), each with the real value. Exceptions: the same chain of base classes
  (``DaqNotFoundError`` is an ``Error``, not a ``DaqError``). Named tuples: the same fields.
* State: constructed fake objects (and what their properties return) hold no public instance
  attribute — everything public is declared on the class, where it is compared.

For the driver (drivers/piezod_nidaqmx/*.py, read with ast): every name it reaches from the
module (``ni.…``, ``self._ni.…``, and a function's local aliases of those) exists in the real
package; every call it makes to a method of a compared class, or to a class of the real package,
binds to the real signature; the NI-DAQmx codes it names are the real ``DAQmxErrors`` members of
those names.
"""

from __future__ import annotations
import __future__

import ast
import enum
import importlib
import inspect
import pkgutil
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FAKES = str(ROOT / "tests" / "fakes")
DRIVER_SOURCES = sorted((ROOT / "drivers" / "piezod_nidaqmx").glob("*.py"))
# the enums the fake keeps a subset of, each member with the real value
SUBSET_ENUMS = {"nidaqmx.error_codes.DAQmxErrors"}
# dunders that describe a class rather than its interface
HOUSEKEEPING = {"__module__", "__qualname__", "__doc__", "__dict__", "__weakref__", "__annotations__",
                "__firstlineno__", "__static_attributes__", "__slots__", "__hash__", "__orig_bases__",
                "__abstractmethods__", "__parameters__", "__annotate__"}


def _ours(name: str) -> bool:
    return name == "nidaqmx" or name.startswith("nidaqmx.")


def _import_tree(fake: bool) -> dict[str, types.ModuleType]:
    """Every module of one nidaqmx tree, imported under its own name, sys.modules and sys.path
    left as they were."""
    saved = {n: m for n, m in sys.modules.items() if _ours(n)}
    path = list(sys.path)
    for n in saved:
        del sys.modules[n]
    sys.path[:] = ([FAKES] if fake else []) + [p for p in path if Path(p or ".").resolve() != Path(FAKES)]
    importlib.invalidate_caches()
    try:
        root = importlib.import_module("nidaqmx")
        names = [m.name for m in pkgutil.walk_packages(root.__path__, "nidaqmx.")] if fake else FAKE_MODULES
        for name in names:
            importlib.import_module(name)
        return {n: m for n, m in sys.modules.items() if _ours(n)}
    finally:
        for n in [n for n in sys.modules if _ours(n)]:
            del sys.modules[n]
        sys.modules.update(saved)
        sys.path[:] = path


FAKE_MODULES: list[str] = []
FAKE = _import_tree(fake=True)
FAKE_MODULES[:] = sorted(FAKE)
try:
    REAL = _import_tree(fake=False)
except ImportError as exc:  # a failure, not a skip: the dev extra installs it, and a skip would hide drift
    REAL = {}
    REAL_MISSING = f"the real nidaqmx is not importable ({exc}): pip install -e '.[dev]' (nidaqmx==1.7.0)"
else:
    REAL_MISSING = ""


@pytest.fixture(autouse=True)
def _real_package():
    if REAL_MISSING:
        pytest.fail(REAL_MISSING)
    assert REAL["nidaqmx"].__file__ and FAKES not in REAL["nidaqmx"].__file__
    assert FAKE["nidaqmx"].__file__.startswith(FAKES)


# -- what the fake defines ------------------------------------------------------------------------
FAKE_DICTS = {id(vars(m)) for m in FAKE.values()}
FAKE_CLASSES = {id(v) for m in FAKE.values() for v in vars(m).values()
                if isinstance(v, type) and v.__module__ in FAKE and vars(FAKE[v.__module__]).get(v.__name__) is v}


def _in_fake(obj) -> bool:
    """Defined by the fake tree (sys.modules no longer holds it: judged by the module dicts)."""
    if isinstance(obj, type):
        if id(obj) in FAKE_CLASSES:
            return True
        members = [m.fget if isinstance(m, property) else m for m in vars(obj).values()]
        return any(id(getattr(m, "__globals__", None)) in FAKE_DICTS for m in members)
    return id(getattr(obj, "__globals__", None)) in FAKE_DICTS


def _public_names(mod: types.ModuleType):
    """(name, value) of what ``mod`` itself offers: its submodules, the fake's classes and
    functions (re-exports included), its values; not what it imported from elsewhere."""
    for name, obj in vars(mod).items():
        if name.startswith("_") or name == "FAKE_ONLY":
            continue
        if isinstance(obj, types.ModuleType):
            if obj.__name__ == f"{mod.__name__}.{name}":
                yield name, obj
        elif isinstance(obj, type | types.FunctionType | types.BuiltinFunctionType):
            if _in_fake(obj):
                yield name, obj
        elif not isinstance(obj, __future__._Feature):
            yield name, obj


def _kind(obj) -> str:
    if isinstance(obj, types.ModuleType):
        return "module"
    if isinstance(obj, enum.EnumMeta):
        return "enum"
    if isinstance(obj, type):
        return "class"
    if callable(obj):
        return "function"
    return "value"


def _strip(name: str) -> str:
    return name.lstrip("_")


def _annotated_class(fget, globals_):
    ann = getattr(fget, "__annotations__", {}).get("return")
    if isinstance(ann, str):
        return globals_.get(ann)
    return ann


def _nested_real(real_cls, prop: str, fake_cls):
    """The real class a real property returns: its annotation, else the class named as the fake's
    (without its underscore) in the property's module."""
    fget = inspect.getattr_static(real_cls, prop).fget
    found = _annotated_class(fget, fget.__globals__)
    if isinstance(found, type):
        return found
    return fget.__globals__.get(_strip(fake_cls.__name__))


def class_pairs() -> list[tuple[str, type, type | None]]:
    """(where, fake class, real class or None) for every class the fake stands in for."""
    pairs, seen = [], {}
    todo = []
    for modname, mod in sorted(FAKE.items()):
        fake_only = set(getattr(mod, "FAKE_ONLY", ()))
        real_mod = REAL.get(modname)
        for name, obj in _public_names(mod):
            if isinstance(obj, type) and name not in fake_only:
                todo.append((f"{modname}.{name}", obj, getattr(real_mod, name, None)))
    while todo:
        where, fake_cls, real_cls = todo.pop(0)
        if fake_cls in seen:
            continue
        seen[fake_cls] = where
        pairs.append((where, fake_cls, real_cls))
        if real_cls is None:
            continue
        for klass in _fake_mro(fake_cls):
            for name, member in vars(klass).items():
                if isinstance(member, property):
                    nested = _annotated_class(member.fget, member.fget.__globals__)
                    if isinstance(nested, type) and _in_fake(nested) and hasattr(real_cls, name):
                        todo.append((f"{where}.{name} -> {nested.__name__}", nested,
                                     _nested_real(real_cls, name, nested)))
    return pairs


def _fake_mro(cls) -> list[type]:
    return [k for k in cls.__mro__ if _in_fake(k)]


PAIRS = class_pairs() if REAL else []


# -- comparisons ----------------------------------------------------------------------------------
def _member_kind(obj) -> str:
    for kind in (property, staticmethod, classmethod):
        if isinstance(obj, kind):
            return kind.__name__
    if inspect.isfunction(obj) or inspect.ismethoddescriptor(obj) or inspect.isbuiltin(obj):
        return "function"
    return type(obj).__name__


def _default_key(value):
    if value is inspect.Parameter.empty:
        return "<none>"
    if isinstance(value, enum.Enum):
        return f"{type(value).__name__}.{value.name}={value.value!r}"
    if _ours(type(value).__module__):  # a sentinel of the package's own
        return f"<{type(value).__name__}>"
    return repr(value)


def _params(fn) -> list[tuple[str, str, str]]:
    return [(p.name, p.kind.name, _default_key(p.default)) for p in inspect.signature(fn).parameters.values()]


def _show(params) -> str:
    return "(" + ", ".join(name + ("" if d == "<none>" else f"={d}") + ("" if k == "POSITIONAL_OR_KEYWORD"
                                                                          else f" [{k}]")
                           for name, k, d in params) + ")"


def compare_class(where: str, fake_cls: type, real_cls) -> list[str]:
    """What differs between a fake class and the real one; [] when it conforms."""
    if real_cls is None:
        return [f"{where}: the real package has no such class"]
    if not isinstance(real_cls, type):
        return [f"{where}: the real one is a {_kind(real_cls)}, not a class"]
    if _strip(fake_cls.__name__) != real_cls.__name__:
        return [f"{where}: the fake's {fake_cls.__name__} stands for the real {real_cls.__name__}"]
    if issubclass(fake_cls, enum.Enum):
        return _compare_enum(where, fake_cls, real_cls)
    if issubclass(fake_cls, tuple) and hasattr(fake_cls, "_fields"):
        real_fields = getattr(real_cls, "_fields", None)
        return [] if fake_cls._fields == real_fields else [f"{where}: fields {fake_cls._fields} != real {real_fields}"]
    out = []
    if issubclass(fake_cls, BaseException):
        fake_chain = [_strip(k.__name__) for k in fake_cls.__mro__]
        real_chain = [k.__name__ for k in real_cls.__mro__]
        if fake_chain != real_chain:
            out.append(f"{where}: base classes {fake_chain} != real {real_chain}")
    for name in sorted({n for k in _fake_mro(fake_cls) for n in vars(k)}):
        if name in HOUSEKEEPING or (name.startswith("_") and not name.startswith("__")):
            continue
        fake_m = inspect.getattr_static(fake_cls, name)
        try:
            real_m = inspect.getattr_static(real_cls, name)
        except AttributeError:
            out.append(f"{where}.{name}: the real {real_cls.__name__} has no {name}")
            continue
        fk, rk = _member_kind(fake_m), _member_kind(real_m)
        if fk != rk:
            out.append(f"{where}.{name}: a {fk} in the fake, a {rk} in the real package")
            continue
        if fk == "property":
            if fake_m.fset is not None and real_m.fset is None:
                out.append(f"{where}.{name}: the fake can set it, the real package cannot")
            continue
        ff = fake_m.__func__ if fk in ("staticmethod", "classmethod") else fake_m
        rf = real_m.__func__ if rk in ("staticmethod", "classmethod") else real_m
        try:
            rp = _params(rf)
        except (TypeError, ValueError):  # a C slot without a signature
            continue
        if name == "__init__" and any(p[0] == "interpreter" for p in rp):
            continue  # built by the package from its interpreter: the fake builds it its own way
        fp = _params(ff)
        if fp != rp:
            out.append(f"{where}.{name}: fake {_show(fp)} != real {_show(rp)}")
    return out


def _compare_enum(where, fake_cls, real_cls) -> list[str]:
    if not issubclass(real_cls, enum.Enum):
        return [f"{where}: the real one is not an enum"]
    fake_m = {m.name: m.value for m in fake_cls}
    real_m = {m.name: m.value for m in real_cls}
    real_where = f"{fake_cls.__module__}.{fake_cls.__name__}"
    if real_where in SUBSET_ENUMS:
        wrong = {n: v for n, v in fake_m.items() if real_m.get(n, object()) != v}
        return [f"{where}: members not in the real enum with those values: "
                f"{ {n: (v, real_m.get(n)) for n, v in wrong.items()} }"] if wrong else []
    return [] if fake_m == real_m else [f"{where}: members {fake_m} != real {real_m}"]


# -- the fake against the real package -------------------------------------------------------------
@pytest.mark.parametrize("modname", sorted(FAKE))
def test_every_name_a_fake_module_defines_is_the_real_modules_or_declared_fake_only(modname):
    mod, real = FAKE[modname], REAL.get(modname)
    assert real is not None, f"the fake has module {modname}; the real package has none"
    fake_only = getattr(mod, "FAKE_ONLY", ())
    problems = []
    for name in fake_only:
        if name not in vars(mod):
            problems.append(f"{modname}.FAKE_ONLY names {name}, which the fake does not define")
        elif hasattr(real, name):
            problems.append(f"{modname}.{name} is in FAKE_ONLY but the real module has it: compare it instead")
    for name, obj in _public_names(mod):
        if name in fake_only:
            continue
        if not hasattr(real, name):
            problems.append(f"{modname}.{name}: the real module has no {name} (a test knob goes in FAKE_ONLY)")
        elif _kind(obj) != _kind(getattr(real, name)) and "value" not in (_kind(obj), _kind(getattr(real, name))):
            problems.append(f"{modname}.{name}: a {_kind(obj)} in the fake, a {_kind(getattr(real, name))} in the real")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize(("where", "fake_cls", "real_cls"), PAIRS, ids=[p[0] for p in PAIRS])
def test_each_fake_class_has_the_real_classes_members_signatures_and_values(where, fake_cls, real_cls):
    problems = compare_class(where, fake_cls, real_cls)
    assert not problems, "\n".join(problems)


def test_every_class_the_fake_defines_is_compared_or_declared_fake_only():
    compared = {p[1] for p in PAIRS}
    loose = []
    for modname, mod in FAKE.items():
        fake_only = set(getattr(mod, "FAKE_ONLY", ()))
        for name, obj in vars(mod).items():
            if isinstance(obj, type) and obj.__module__ == modname and obj not in compared and name not in fake_only:
                loose.append(f"{modname}.{name}")
    assert not loose, (f"classes of the fake that nothing compares with the real package: {loose} — return them "
                       f"from a property annotated with them, or list them in their module's FAKE_ONLY")
    wanted = {"Task", "_AIChannelCollection", "_AOChannelCollection", "_Timing", "_Triggers", "_StartTrigger",
              "System", "_DeviceCollection", "Device", "WatchdogTask", "AOExpirationState", "DaqError",
              "DaqNotFoundError", "DaqNotSupportedError", "TerminalConfiguration", "AcquisitionType", "Edge",
              "WatchdogAOExpirState", "DAQmxErrors"}
    assert wanted <= {c.__name__ for c in compared}


def _constructed():
    ni = FAKE["nidaqmx"]
    return {"Task": ni.Task("conformance"), "WatchdogTask": ni.system.watchdog.WatchdogTask("Dev1", "conformance-wd"),
            "System": ni.system.System.local(), "Device": ni.system.Device("Dev1")}


def test_fake_objects_keep_their_state_private_so_what_they_show_is_compared(monkeypatch):
    monkeypatch.delenv("FAKE_NIDAQMX_DEVICES", raising=False)
    monkeypatch.delenv("FAKE_NIDAQMX_NO_RUNTIME", raising=False)
    todo, public, seen = list(_constructed().items()), [], 0
    while todo:
        where, obj = todo.pop()
        seen += 1
        public += [f"{where}.{k}" for k in vars(obj) if not k.startswith("_")]
        for klass in _fake_mro(type(obj)):
            for name, member in vars(klass).items():
                if not isinstance(member, property):
                    continue
                nested = _annotated_class(member.fget, member.fget.__globals__)
                if isinstance(nested, type) and _in_fake(nested) and nested is not type(obj):
                    todo.append((f"{where}.{name}", getattr(obj, name)))
    assert not public, f"public instance attributes the conformance test cannot compare: {public}"
    assert seen >= 9  # the task's collections, timing, triggers and start trigger; devices; a device's channels


# -- the driver against the real package -----------------------------------------------------------
ROOTS = {"ni": ["ni"], "nidaqmx": ["ni"]}  # the module, as the driver's functions name it


def _chain(node, roots) -> list[str] | None:
    """``ni.system.System.local`` as ["ni", "system", "System", "local"]; ``self._ni`` is ``ni``, and
    a local alias (``tc = self._ni.constants.TerminalConfiguration``) stands for its chain."""
    parts = []
    while isinstance(node, ast.Attribute):
        if isinstance(node.value, ast.Name) and node.value.id == "self" and node.attr == "_ni":
            return ["ni", *reversed(parts)]
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name) and node.id in roots:
        return [*roots[node.id], *reversed(parts)]
    return None


def _resolve(chain: list[str]):
    obj = REAL["nidaqmx"]
    for part in chain[1:]:
        obj = getattr(obj, part)
    return obj


def _scopes():
    """(file, node, roots) for every node of the driver's sources, with the aliases of its function."""
    for path in DRIVER_SOURCES:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        funcs = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)]
        inside = {id(n) for f in funcs for n in ast.walk(f) if n is not f}
        for scope in [tree, *funcs]:
            roots = dict(ROOTS)
            nodes = [n for n in ast.walk(scope) if scope is not tree or id(n) not in inside]
            for n in nodes:  # aliases, in source order
                if isinstance(n, ast.Assign) and len(n.targets) == 1 and isinstance(n.targets[0], ast.Name):
                    chain = _chain(n.value, roots) if isinstance(n.value, ast.Attribute | ast.Name) else None
                    if chain is not None:
                        roots[n.targets[0].id] = chain
            for n in nodes:
                yield path.name, n, roots


def test_every_name_the_driver_reaches_through_nidaqmx_exists_in_the_real_package():
    missing, reached = [], set()
    for fname, node, roots in _scopes():
        if isinstance(node, ast.Import):
            for alias in node.names:
                if _ours(alias.name) and alias.name not in REAL:
                    missing.append(f"{fname}:{node.lineno}: import {alias.name}")
        chain = _chain(node, roots) if isinstance(node, ast.Attribute) else None
        if chain is None:
            continue
        try:
            _resolve(chain)
            reached.add(".".join(chain))
        except AttributeError:
            missing.append(f"{fname}:{node.lineno}: {'.'.join(chain)}")
    assert not missing, "the driver uses names the real nidaqmx does not have:\n" + "\n".join(missing)
    assert {"ni.system.System.local", "ni.errors.DaqError", "ni.errors.DaqNotFoundError", "ni.Task",
            "ni.system.watchdog.WatchdogTask", "ni.constants.WatchdogAOExpirState.VOLTAGE",
            "ni.constants.TerminalConfiguration.NRSE", "ni.constants.AcquisitionType.HW_TIMED_SINGLE_POINT"} <= reached


def _real_methods() -> dict[str, list]:
    """Method name → the real functions of that name, over the classes the fake stands in for."""
    out: dict[str, list] = {}
    for _, fake_cls, real_cls in PAIRS:
        if not isinstance(real_cls, type) or issubclass(fake_cls, enum.Enum | tuple | BaseException):
            continue
        for name in {n for k in _fake_mro(fake_cls) for n in vars(k)}:
            member = inspect.getattr_static(real_cls, name, None)
            if not name.startswith("_") and inspect.isfunction(member):
                out.setdefault(name, []).append(member)
    return out


def test_every_call_the_driver_makes_into_nidaqmx_binds_to_the_real_signature():
    methods, wrong, bound = _real_methods(), [], set()
    for fname, node, roots in _scopes():
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
            continue
        args = [object()] * len(node.args)
        kwargs = {k.arg: object() for k in node.keywords if k.arg is not None}
        chain = _chain(node.func, roots)
        if chain is not None:  # a function or class of the package itself
            target = _resolve(chain)
            targets, label, self_arg = ([target] if callable(target) else []), ".".join(chain), []
        elif not (isinstance(node.func.value, ast.Name) and node.func.value.id == "self"):  # a task's method
            targets, label, self_arg = methods.get(node.func.attr, []), node.func.attr, [object()]
        else:  # the driver's own
            continue
        for fn in targets:
            try:
                inspect.signature(fn).bind(*self_arg, *args, **kwargs)
                bound.add(label)
            except TypeError as exc:
                wrong.append(f"{fname}:{node.lineno}: {label}({', '.join(['…'] * len(args) + list(kwargs))}) "
                             f"against the real {fn.__qualname__}{inspect.signature(fn)}: {exc}")
    assert not wrong, "\n".join(wrong)
    assert {"add_ai_voltage_chan", "add_ao_voltage_chan", "cfg_samp_clk_timing", "cfg_dig_edge_start_trig", "read",
            "write", "cfg_watchdog_ao_expir_states", "reset_timer", "clear_expiration", "ni.Task",
            "ni.system.watchdog.WatchdogTask", "ni.system.watchdog.AOExpirationState"} <= bound


def test_the_error_codes_the_driver_names_are_the_real_packages():
    from piezod_nidaqmx import daq

    real = REAL["nidaqmx.error_codes"].DAQmxErrors
    codes = set(daq.LATE_CODES) | set(daq.WATCHDOG_UNSUPPORTED_CODES) | set(daq.WATCHDOG_EXPIRED_CODES)
    assert codes == set(daq.ERROR_NAMES)
    wrong = {c: (n, real(c).name if c in real._value2member_map_ else None) for c, n in daq.ERROR_NAMES.items()
             if c not in real._value2member_map_ or real(c).name != n}
    assert not wrong, f"code: (the driver's name, the real name): {wrong}"
    assert REAL["nidaqmx.errors"].DaqError("x", -209802).error_type.name == daq.ERROR_NAMES[-209802]


def test_the_real_daq_not_found_error_is_not_a_daq_error_and_the_fake_agrees():
    """Why ``_open`` must catch it apart: an ``except DaqError`` does not."""
    for tree in (REAL, FAKE):
        errors = tree["nidaqmx.errors"]
        assert not issubclass(errors.DaqNotFoundError, errors.DaqError)
        assert issubclass(errors.DaqNotFoundError, errors.Error) and issubclass(errors.DaqError, errors.Error)
