"""One settings dataclass per command: its command-line options and its ``--config`` TOML file both
come from it, so a default, a type, a check and a help text are each written once.

A field is declared with :func:`opt` (default, help, and optionally choices, a check, a metavar).
:func:`add_options` generates the argparse options (``--rate-weight`` for the field ``rate_weight``;
a bool defaulting to False becomes a flag, one defaulting to True a ``--no-...`` flag; tuples are comma
lists); :func:`resolve` builds the dataclass from the defaults, then the ``--config`` file (its keys are
the option names with ``_`` for ``-``), then the options given on the command line, and validates it.
Every error is one line that names the option, or the file, line and key, it came from.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import tomllib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A setting is wrong: ``key`` names the field (None: the file as a whole)."""

    def __init__(self, key: str | None, message: str) -> None:
        super().__init__(message)
        self.key = key
        self.message = message


# -- declaring fields ----------------------------------------------------------------------------------
Check = Callable[[Any], "str | None"]  # returns an error message (without the option's name) or None


def opt(
    default: Any,
    help: str,
    *,
    choices: Sequence[str] | Callable[[], Sequence[str]] | None = None,
    check: Check | None = None,
    metavar: str | None = None,
    cli: bool = True,
    run: bool = True,
    sweep: bool = True,
    planner: bool = False,
) -> Any:
    """A settings field. ``choices`` may be a callable (a registry's names, looked up late); ``check``
    refuses a value with a message; ``cli`` False keeps it out of the command line (the file only);
    ``run`` False marks a field that does not change a run's numbers (output folder, progress bars,
    workers): it is left out of the run's identity; ``sweep`` False keeps it out of the lists a sweep
    command (``auv compare``) can vary; ``planner`` marks a setting of the planner itself (horizon,
    weights, samples): an oracle is the bound of a row only with the same planner settings."""
    return field(
        default=default,
        metadata={
            "help": help,
            "choices": choices,
            "check": check,
            "metavar": metavar,
            "cli": cli,
            "run": run,
            "sweep": sweep,
            "planner": planner,
        },
    )


def gt(lo: float) -> Check:
    return lambda v: (
        None
        if v is None or (isinstance(v, (int, float)) and math.isfinite(v) and v > lo)
        else f"must be a finite number > {lo:g} (got {v!r})"
    )


def ge(lo: float) -> Check:
    return lambda v: (
        None
        if v is None or (isinstance(v, (int, float)) and math.isfinite(v) and v >= lo)
        else f"must be a finite number >= {lo:g} (got {v!r})"
    )


def within(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> Check:
    def check(v):
        if v is None:
            return None
        ok = (
            isinstance(v, (int, float))
            and math.isfinite(v)
            and (v > lo if lo_open else v >= lo)
            and (v < hi if hi_open else v <= hi)
        )
        return (
            None if ok else f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'} (got {v!r})"
        )

    return check


def each(check: Check) -> Check:
    """Apply ``check`` to every element of a tuple."""

    def run(v):
        for x in v or ():
            msg = check(x)
            if msg:
                return msg
        return None

    return run


def nonempty(v) -> str | None:
    return None if v else "expected at least one value"


def choices_of(f: dataclasses.Field) -> tuple[str, ...] | None:
    c = f.metadata.get("choices")
    if c is None:
        return None
    return tuple(c() if callable(c) else c)


# -- types ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Kind:
    """A field's type, reduced to what parsing needs: base (int, float, str, bool), whether it is a
    tuple (``length`` None: any length), and whether None is allowed."""

    base: type
    tuple_: bool = False
    length: int | None = None
    optional: bool = False


def kind_of(tp) -> Kind:
    optional = False
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        optional = len(args) < len(typing.get_args(tp))
        if len(args) != 1:
            raise TypeError(f"unsupported settings type {tp}")
        tp = args[0]
        origin = typing.get_origin(tp)
    if origin is tuple:
        targs = typing.get_args(tp)
        if len(targs) == 2 and targs[1] is Ellipsis:
            return Kind(targs[0], True, None, optional)
        if targs and all(a is targs[0] for a in targs):
            return Kind(targs[0], True, len(targs), optional)
        raise TypeError(f"unsupported settings type {tp}")
    if tp in (int, float, str, bool):
        return Kind(tp, False, None, optional)
    raise TypeError(f"unsupported settings type {tp}")


def hints(cls) -> dict[str, Kind]:
    h = typing.get_type_hints(cls)
    return {f.name: kind_of(h[f.name]) for f in fields(cls)}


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


# -- validation ----------------------------------------------------------------------------------------
def check_fields(obj) -> None:
    """The per-field checks and choices; raises ConfigError naming the first bad field. Call it from
    ``__post_init__``, before any check across fields."""
    for f in fields(obj):
        v = getattr(obj, f.name)
        known = choices_of(f)
        if known is not None and v is not None:
            values = v if isinstance(v, tuple) else (v,)
            for x in values:
                if str(x).lower() not in known:
                    raise ConfigError(f.name, f"unknown name {x!r} (known: {', '.join(known)})")
        check = f.metadata.get("check")
        if check is not None:
            msg = check(v)
            if msg:
                raise ConfigError(f.name, msg)


def identity(obj) -> dict:
    """The fields that determine a run's numbers (``run`` True), as a plain dict."""
    return {f.name: getattr(obj, f.name) for f in fields(obj) if f.metadata.get("run", True)}


# -- the command line --------------------------------------------------------------------------------
def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_options(parser: argparse.ArgumentParser, cls, skip: Sequence[str] = ()) -> None:
    """One option per field of ``cls`` (plus ``--config``); values are parsed and checked by
    :func:`resolve`, so argparse only collects the text."""
    parser.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="a TOML file of settings (keys: these options with _ for -); options given here override it",
    )
    kinds = hints(cls)
    for f in fields(cls):
        if not f.metadata.get("cli", True) or f.name in skip:
            continue
        k = kinds[f.name]
        help_ = f.metadata.get("help", "").replace("%", "%%")  # argparse formats help with %
        known = choices_of(f)
        if known:
            help_ += f" ({'|'.join(known)})" if len(", ".join(known)) < 60 else f" (one of {', '.join(known)})"
        if k.base is bool and not k.tuple_:
            if f.default is True:
                parser.add_argument(
                    "--no-" + f.name.replace("_", "-"),
                    dest=f.name,
                    action="store_false",
                    default=argparse.SUPPRESS,
                    help=help_,
                )
            else:
                parser.add_argument(
                    flag(f.name), dest=f.name, action="store_true", default=argparse.SUPPRESS, help=help_
                )
            continue
        if f.default is not None and f.default is not MISSING:
            d = f.default
            help_ += f" (default: {','.join(map(str, d)) if isinstance(d, tuple) else d})"
        metavar = f.metadata.get("metavar") or ("LIST" if k.tuple_ else k.base.__name__.upper())
        parser.add_argument(flag(f.name), dest=f.name, default=argparse.SUPPRESS, metavar=metavar, help=help_)


def _key_line(text: str, key: str) -> int | None:
    m = re.search(rf"^\s*{re.escape(key)}\s*=", text, flags=re.M)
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
    kinds = hints(cls)
    names = [f.name for f in fields(cls) if f.name not in exclude]
    values: dict[str, Any] = {}
    where: dict[str, str] = {}
    if config:
        doc, text = read_toml(config)
        for key, v in doc.items():
            line = _key_line(text, key)
            at = f"{config}:{line}: key {key!r}" if line else f"{config}: key {key!r}"
            name = key.replace("-", "_")
            if name not in names:
                raise ConfigError(None, f"{at}: unknown key (known: {', '.join(names)})")
            try:
                values[name] = from_toml(v, kinds[name])
            except ValueError as exc:
                raise ConfigError(None, f"{at}: {exc}") from None
            where[name] = at
    for name, v in given.items():
        if name not in names:
            continue
        if isinstance(v, str) and not (kinds[name].base is str and not kinds[name].tuple_):
            try:
                v = from_text(v, kinds[name])
            except ValueError as exc:
                raise ConfigError(None, f"{flag(name)}: {exc}") from None
        values[name] = v
        where[name] = flag(name)
    try:
        return cls(**values)
    except ConfigError as exc:
        if exc.key is None:
            raise
        src = where.get(exc.key, flag(exc.key))
        raise ConfigError(exc.key, f"{src}: {exc.message}") from None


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


def to_toml(obj, header: str = "") -> str:
    """The settings as a TOML file that ``--config`` reads back (None values are left out: defaults)."""
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    for f in fields(obj):
        v = getattr(obj, f.name)
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            continue
        lines.append(f"{f.name} = {_toml_value(v)}")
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
