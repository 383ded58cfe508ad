"""Command settings: one dataclass per command, its command-line options and its ``--config`` TOML file
both generated from it, so a default, a type, a check and a help text are each written once.

Fields are declared with ``dynamics.settings.opt`` (and checked there, type checks included); a
field made with ``dynamics.settings.table`` nests a part's own settings dataclass (the learner's, a
planner's, the filter's). On the command line every field of every table is a flat option
(``--horizon`` for ``[linear] horizon``; a name two tables share, such as ``horizon``, sets it in
both); in a TOML file a table's fields go in its table ``[linear]``, the command's own at the top,
named like the options with ``_`` for ``-`` (a table's key written at the top sets it as its option
does, in every table that has it, unless the table itself says otherwise). :func:`resolve` builds
the settings from the defaults, then the file, then the options given, and validates them; every
error is one line that names the option, or the file, line and key, it came from. :func:`build`
makes settings from flat names (a sweep's values, a benchmark row's own settings).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any

from dynamics.settings import (  # noqa: F401  (re-exported: the commands declare their fields with these)
    ConfigError,
    Seed,
    bounded,
    check_fields,
    choices_of,
    each,
    ge,
    gt,
    is_table,
    nonempty,
    opt,
    within,
)


# -- types ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Kind:
    """A field's type, reduced to what parsing needs: base (int, float, str, bool), whether it is a
    tuple (``length`` None: any length), whether None is allowed."""

    base: type
    tuple_: bool = False
    length: int | None = None
    optional: bool = False


def _strip(tp):
    return typing.get_args(tp)[0] if typing.get_origin(tp) is typing.Annotated else tp


def kind_of(tp) -> Kind:
    tp = _strip(tp)
    optional = False
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        optional = len(args) < len(typing.get_args(tp))
        if len(args) != 1:
            raise TypeError(f"unsupported settings type {tp}")
        tp = _strip(args[0])
        origin = typing.get_origin(tp)
    if origin is tuple:
        targs = [_strip(a) for a in typing.get_args(tp)]
        if len(targs) == 2 and targs[1] is Ellipsis:
            return Kind(targs[0], True, None, optional)
        if targs and all(a is targs[0] for a in targs):
            return Kind(targs[0], True, len(targs), optional)
        raise TypeError(f"unsupported settings type {tp}")
    if tp in (int, float, str, bool):
        return Kind(tp, False, None, optional)
    raise TypeError(f"unsupported settings type {tp}")


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def hints(cls) -> dict[str, Kind]:
    """The Kind of every plain (not table) field of ``cls``."""
    h = _hints(cls)
    return {f.name: kind_of(h[f.name]) for f in fields(cls) if not is_table(f)}


def tables(cls) -> dict[str, type]:
    """The nested settings tables of ``cls``: name -> settings dataclass."""
    return {f.name: type(f.default_factory()) for f in fields(cls) if is_table(f)}  # type: ignore[operator]


@dataclass(frozen=True)
class Flat:
    """One flat name of a settings class: where it lives (``tables``: None for a field of the class
    itself, else the tables that have it), its field (the first's) and kind."""

    name: str
    tables: tuple[str | None, ...]
    field: dataclasses.Field
    kind: Kind
    default: Any  # the command's default (a table's made by the command's own default factory)
    hint: Any = None  # the declared type


def flat_fields(cls) -> dict[str, Flat]:
    """Every flat name of ``cls``: its own plain fields and every field of its tables (a name two
    tables share is one flat name setting both; a table field may not shadow a plain one)."""
    out: dict[str, Flat] = {}
    kinds, declared = hints(cls), _hints(cls)
    for f in fields(cls):
        if not is_table(f):
            out[f.name] = Flat(f.name, (None,), f, kinds[f.name], f.default, declared[f.name])
    for f in fields(cls):
        if not is_table(f):
            continue
        made = f.default_factory()  # type: ignore[operator]
        tk, th = hints(type(made)), _hints(type(made))
        for g in fields(made):
            if g.name in out:
                if out[g.name].tables == (None,):
                    raise TypeError(f"{cls.__name__}: [{f.name}].{g.name} shadows the field {g.name}")
                out[g.name] = dataclasses.replace(out[g.name], tables=(*out[g.name].tables, f.name))
            else:
                out[g.name] = Flat(g.name, (f.name,), g, tk[g.name], getattr(made, g.name), th[g.name])
    return out


TYPE_WORD = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def _scalar_from_text(text: str, base: type):
    text = text.strip()
    if base is str:
        return text
    if base is int:
        return int(text)
    if base is float:
        return float(text)
    if base is bool:
        low = text.lower()
        if low in ("true", "yes", "1", "on"):
            return True
        if low in ("false", "no", "0", "off"):
            return False
        raise ValueError(text)
    raise TypeError(base)


def split_list(text: str) -> list[str]:
    """'a,b(x=1,y=2),c' -> ['a', 'b(x=1,y=2)', 'c']: a comma list whose items may hold commas inside
    parentheses (a benchmark row with its own settings)."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
            continue
        depth += {"(": 1, ")": -1}.get(ch, 0)
        cur += ch
    parts.append(cur)
    return [p.strip() for p in parts if p.strip() != ""]


def from_text(text: str, kind: Kind):
    """A command-line value: a scalar, or a comma list for a tuple."""
    if kind.tuple_:
        items = split_list(text)
        try:
            value = tuple(_scalar_from_text(t, kind.base) for t in items)
        except ValueError:
            raise ValueError(
                f"expected a comma list of {TYPE_WORD[kind.base].split(' ', 1)[1]}s, got {text!r}"
            ) from None
        if kind.length is not None and len(value) != kind.length:
            raise ValueError(f"expected {kind.length} comma-separated values, got {text!r}")
        return value
    try:
        return _scalar_from_text(text, kind.base)
    except ValueError:
        raise ValueError(f"expected {TYPE_WORD[kind.base]}, got {text!r}") from None


def _scalar_from_toml(v, base: type):
    if base is float and isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    if base is int and isinstance(v, int) and not isinstance(v, bool):
        return v
    if base is str and isinstance(v, str):
        return v
    if base is bool and isinstance(v, bool):
        return v
    raise ValueError(f"expected {TYPE_WORD[base]}, got {v!r}")


def from_toml(v, kind: Kind):
    """A TOML value of the field's type (a list for a tuple; a lone value is a list of one)."""
    if kind.tuple_:
        items = v if isinstance(v, list) else [v]
        try:
            value = tuple(_scalar_from_toml(x, kind.base) for x in items)
        except ValueError:
            raise ValueError(f"expected a list of {TYPE_WORD[kind.base].split(' ', 1)[1]}s, got {v!r}") from None
        if kind.length is not None and len(value) != kind.length:
            raise ValueError(f"expected a list of {kind.length} values, got {v!r}")
        return value
    return _scalar_from_toml(v, kind.base)


def identity(obj) -> dict:
    """The fields that determine a run's numbers (``run`` True), as a plain dict (tables nested)."""
    out = {}
    for f in fields(obj):
        if not f.metadata.get("run", True):
            continue
        v = getattr(obj, f.name)
        out[f.name] = identity(v) if is_table(f) else v
    return out


# -- the command line --------------------------------------------------------------------------------
def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_options(parser: argparse.ArgumentParser, cls, skip: Sequence[str] = ()) -> None:
    """One option per flat name of ``cls`` (plus ``--config``); values are parsed and checked by
    :func:`resolve`, so argparse only collects the text."""
    parser.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="a TOML file of settings (keys: these options with _ for -; a part's settings in its own table, "
        "[learner], [linear], [mppi], ...); options given here override it",
    )
    for name, fl in flat_fields(cls).items():
        f, k = fl.field, fl.kind
        if not f.metadata.get("cli", True) or name in skip:
            continue
        help_ = f.metadata.get("help", "").replace("%", "%%")  # argparse formats help with %
        known = choices_of(f)
        if known:
            help_ += f" ({'|'.join(known)})" if len(", ".join(known)) < 60 else f" (one of {', '.join(known)})"
        if fl.tables != (None,):
            help_ += " [" + ", ".join(f"[{t}]" for t in fl.tables) + "]"
        if k.base is bool and not k.tuple_:
            on = fl.default is True
            parser.add_argument(
                ("--no-" + name.replace("_", "-")) if on else flag(name),
                dest=name,
                action="store_false" if on else "store_true",
                default=argparse.SUPPRESS,
                help=help_,
            )
            continue
        if fl.default is not None and fl.default is not MISSING:
            d = fl.default
            help_ += f" (default: {','.join(map(str, d)) if isinstance(d, tuple) else d})"
        metavar = f.metadata.get("metavar") or ("LIST" if k.tuple_ else k.base.__name__.upper())
        parser.add_argument(flag(name), dest=name, default=argparse.SUPPRESS, metavar=metavar, help=help_)


# -- building settings ---------------------------------------------------------------------------------
def _make(cls, top: dict, tabs: dict[str, dict], where: dict[tuple[str | None, str], str]):
    """``cls`` from its own values and each table's; a bad value names where it came from."""
    built = {}
    for f in fields(cls):
        if not is_table(f):
            continue
        tname, made = f.name, f.default_factory()  # type: ignore[operator]
        try:
            built[tname] = dataclasses.replace(made, **tabs[tname]) if tabs.get(tname) else made
        except ConfigError as exc:
            if exc.key is None:
                raise
            src = where.get((tname, exc.key), f"[{tname}] {exc.key}")
            raise ConfigError(exc.key, f"{src}: {exc.message}") from None
    try:
        return cls(**top, **built)
    except ConfigError as exc:
        if exc.key is None:
            raise
        src = where.get((None, exc.key), flag(exc.key))
        raise ConfigError(exc.key, f"{src}: {exc.message}") from None


def build(cls, flat: Mapping[str, Any], where: Mapping[str, str] | None = None, base=None):
    """``cls`` from values by flat name (every table that has a name gets it), over ``base`` (an
    instance whose values the others keep; default: the defaults). ``where`` names each value's
    source in errors (default: its option)."""
    names = flat_fields(cls)
    top: dict = {}
    tabs: dict[str, dict] = {}
    if base is not None:
        for f in fields(cls):
            if is_table(f):
                tabs[f.name] = {g.name: getattr(getattr(base, f.name), g.name) for g in fields(getattr(base, f.name))}
            else:
                top[f.name] = getattr(base, f.name)
    srcs: dict[tuple[str | None, str], str] = {}
    for name, v in flat.items():
        if name not in names:
            raise ConfigError(name, f"{flag(name)}: not a setting of {cls.__name__}")
        for t in names[name].tables:
            (top if t is None else tabs.setdefault(t, {}))[name] = v
            srcs[(t, name)] = (where or {}).get(name, flag(name))
    return _make(cls, top, tabs, srcs)


def flat_get(obj, name: str, prefer: str | None = None):
    """The value of a flat name: a field of ``obj`` itself, else of table ``prefer`` if it has it, else
    of the first table that does."""
    fl = flat_fields(type(obj))[name]
    if fl.tables == (None,):
        return getattr(obj, name)
    t = prefer if prefer in fl.tables else fl.tables[0]
    return getattr(getattr(obj, str(t)), name)


def _key_line(text: str, key: str, table: str | None = None) -> int | None:
    start = 0
    if table is not None:
        m = re.search(rf"^\s*\[\s*{re.escape(table)}\s*\]", text, flags=re.M)
        if not m:
            return None
        start = m.end()
    m = re.compile(rf"^\s*{re.escape(key)}\s*=", flags=re.M).search(text, start)
    return text.count("\n", 0, m.start()) + 1 if m else None


def read_toml(path: str | Path) -> tuple[dict, str]:
    """(the document, its text); a syntax error names the file, line and column."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(None, f"{p}: cannot read the config file: {exc}") from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(None, f"{p}: {exc}") from None


def resolve(
    cls, args: argparse.Namespace | Mapping | None = None, config: str | Path | None = None, exclude: Sequence[str] = ()
):
    """``cls`` built from its defaults, the TOML file ``config`` (or ``args.config``), then the options
    present in ``args``; raises ConfigError with a one-line message naming the source of a bad value."""
    given = dict(vars(args) if isinstance(args, argparse.Namespace) else (args or {}))
    config = config if config is not None else given.pop("config", None)
    given.pop("config", None)
    names = {n: fl for n, fl in flat_fields(cls).items() if n not in exclude}
    own = {n for n, fl in names.items() if fl.tables == (None,)}
    tabs = tables(cls)
    top: dict = {}
    tab_values: dict[str, dict] = {t: {} for t in tabs}
    where: dict[tuple[str | None, str], str] = {}
    if config:
        doc, text = read_toml(config)
        for key, v in doc.items():
            name = key.replace("-", "_")
            if name in tabs and isinstance(v, dict):
                known = hints(tabs[name])
                for k2, v2 in v.items():
                    n2 = k2.replace("-", "_")
                    line = _key_line(text, k2, key)
                    at = f"{config}:{line}: [{key}] key {k2!r}" if line else f"{config}: [{key}] key {k2!r}"
                    if n2 not in known:
                        raise ConfigError(None, f"{at}: unknown key (known: {', '.join(known)})")
                    try:
                        tab_values[name][n2] = from_toml(v2, known[n2])
                    except ValueError as exc:
                        raise ConfigError(None, f"{at}: {exc}") from None
                    where[(name, n2)] = at
                continue
            if isinstance(v, dict):  # a table of no part's
                m = re.search(rf"^\s*\[\s*{re.escape(key)}\s*\]", text, flags=re.M)
                line = text.count("\n", 0, m.start()) + 1 if m else None
                at = f"{config}:{line}: table [{key}]" if line else f"{config}: table [{key}]"
                raise ConfigError(None, f"{at}: unknown table (known: {', '.join(f'[{t}]' for t in tabs)})")
            line = _key_line(text, key)
            at = f"{config}:{line}: key {key!r}" if line else f"{config}: key {key!r}"
            if name not in names:
                listed = ", ".join([*sorted(own), *(f"[{t}]" for t in tabs)])
                raise ConfigError(None, f"{at}: unknown key (known: {listed}, or any table's key)")
            try:
                value = from_toml(v, names[name].kind)
            except ValueError as exc:
                raise ConfigError(None, f"{at}: {exc}") from None
            for t in names[name].tables:  # a table's key at the top: every table that has it, as its option
                if t is None:
                    top[name] = value
                elif name not in tab_values[t]:  # a key in the table itself wins
                    tab_values[t][name] = value
                where.setdefault((t, name), at)
    for name, v in given.items():
        if name not in names:
            continue
        fl = names[name]
        if isinstance(v, str) and not (fl.kind.base is str and not fl.kind.tuple_):
            try:
                v = from_text(v, fl.kind)
            except ValueError as exc:
                raise ConfigError(None, f"{flag(name)}: {exc}") from None
        for t in fl.tables:
            (top if t is None else tab_values[t])[name] = v
            where[(t, name)] = flag(name)
    return _make(cls, top, tab_values, where)


# -- writing a resolved config -----------------------------------------------------------------------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def _toml_lines(obj) -> list[str]:
    lines = []
    for f in fields(obj):
        v = getattr(obj, f.name)
        if is_table(f) or v is None or (isinstance(v, float) and not math.isfinite(v)):
            continue
        lines.append(f"{f.name} = {_toml_value(v)}")
    return lines


def to_toml(obj, header: str = "") -> str:
    """The settings as a TOML file that ``--config`` reads back (None values are left out: defaults);
    each table's settings in its own table."""
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    lines += _toml_lines(obj)
    for f in fields(obj):
        if is_table(f):
            lines += ["", f"[{f.name}]", *_toml_lines(getattr(obj, f.name))]
    return "\n".join(lines) + "\n"


def run_options(out: str) -> list[tuple]:
    """The fields every sweep command ends with (none of them changes a run's numbers): the output
    folder, the executor (local workers or a Dask scheduler), --force and --no-progress."""
    return [
        ("out", str, opt(out, "output folder", run=False)),
        ("workers", int, opt(2, "local processes (0: inline)", check=ge(0), run=False)),
        ("scheduler", str | None, opt(None, "a Dask scheduler address (tcp://host:8786)", run=False)),
        ("force", bool, opt(False, "redo finished runs", run=False)),
        ("no_progress", bool, opt(False, "no progress bars", run=False)),
    ]
