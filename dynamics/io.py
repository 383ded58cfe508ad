"""Atomic result files: a reader never sees a half-written file, and a killed run loses nothing
that was already finished."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import secrets
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over ``path``. The temporary file
    is created with mode 0666 less the umask, by the kernel (mkstemp's 0600 had hidden results from the
    group; reading the umask means setting it, process-wide)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            break
        except FileExistsError:
            continue
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _jsonable(x):
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None  # JSON has no NaN; null reads as "not available"
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def as_json(obj):
    """``obj`` as it reads back from a JSON file (tuples as lists, NaN as null): for comparing a
    stored config with a live one."""
    return json.loads(json.dumps(_jsonable(obj)))


class RunMismatch(ValueError):
    """A finished run in the output folder was made by another version or with another configuration."""


def load_finished(path: str | os.PathLike, config: dict, schema: int) -> dict | None:
    """The summary at ``path`` of a finished run with this ``config`` and ``schema``; None when there is
    none (or it cannot be read: the run is redone). Another schema or another config raises
    RunMismatch: a run is reused only when nothing about it differs, never patched."""
    p = Path(path)
    if not p.is_file():
        return None
    try:
        s = read_json(p)
    except (OSError, ValueError):
        return None
    if s.get("schema") != schema:
        raise RunMismatch(
            f"{p}: this run was written by another version (summary schema {s.get('schema')}, "
            f"now {schema}); use --force to redo it or another --out"
        )
    if as_json(s.get("config")) != as_json(config):
        raise RunMismatch(f"{p}: this run was made with another configuration; use --force to redo it or another --out")
    return s


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    atomic_write_text(path, json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")


def read_json(path: str | os.PathLike):
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def atomic_write_csv(
    path: str | os.PathLike,
    columns: Mapping[str, Sequence | np.ndarray] | None = None,
    rows: Sequence[Sequence] | None = None,
    header: Sequence[str] | None = None,
    metadata: Mapping[str, object] | None = None,
) -> None:
    """Write either named equal-length columns or a header plus rows; ``metadata`` goes first as
    ``# key: value`` lines (the log's preamble, :func:`dynamics.data.read_metadata`)."""
    buf = io.StringIO()
    for key, value in (metadata or {}).items():
        buf.write(f"# {key}: {value}\n")
    w = csv.writer(buf, lineterminator="\n")
    if columns is not None:
        names = list(columns)
        w.writerow(names)
        n = len(next(iter(columns.values()))) if names else 0
        cols = [np.asarray(columns[c]) for c in names]
        for i in range(n):
            w.writerow([_cell(c[i]) for c in cols])
    else:
        w.writerow(list(header or []))
        for r in rows or []:
            w.writerow([_cell(v) for v in r])
    atomic_write_text(path, buf.getvalue())


def _cell(v):
    """Floats as their shortest round-trip text (integral ones without '.0'); NaN as empty."""
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not math.isfinite(v):
            return ""
        return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)
    if isinstance(v, np.integer):
        return str(int(v))
    return v


def read_csv_columns(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The columns of a file :func:`atomic_write_csv` wrote: numbers as float arrays (an empty cell: NaN),
    a column with text in it (a status) as an array of strings; a ``# key: value`` preamble is skipped."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    while rows and rows[0] and rows[0][0].startswith("#"):
        rows = rows[1:]
    names = rows[0] if rows else []
    out = {}
    for j, name in enumerate(names):
        cells = [r[j] for r in rows[1:]]
        try:
            out[name] = np.array([float(c) if c else math.nan for c in cells], dtype=float)
        except ValueError:
            out[name] = np.array(cells, dtype=object)
    return out
