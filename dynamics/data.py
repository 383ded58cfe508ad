"""Loading a vehicle's log, validating it, splitting it, and estimating its sampling period.

Columns: inputs ``u, v, r, th1, ..., thN`` (surge, sway [m/s], yaw rate [rad/s], the N thrusters'
commands; N is read from the header: ``th1`` to ``thN`` present, ``thN+1`` not) and targets
``udot, vdot, rdot``. Any column order; extra columns are ignored; nothing is dropped
silently: a malformed file is refused with ``file:line:column`` in the message. A byte-order mark,
CRLF line ends and blank lines are accepted.

A log may open with a preamble of ``# key: value`` lines before its header (:func:`read_metadata`):
what its thruster columns hold (``thrusters: commands`` or ``thrusters: speeds``; a log without the
line is taken as speeds, as the Dagon log records), and the recording's clock at t = 0 (``t0``, in
seconds since the UNIX epoch), so results computed on it keep the recording's time base.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .registry import Registry

STATES = ("u", "v", "r")
TARGETS = ("udot", "vdot", "rdot")


def thruster_columns(n: int) -> tuple[str, ...]:
    """The command columns of an N-thruster log: th1 ... thN."""
    return tuple(f"th{j + 1}" for j in range(n))


def columns(n: int = 3) -> tuple[str, ...]:
    """Every column of an N-thruster log, inputs then targets."""
    return STATES + thruster_columns(n) + TARGETS


INPUTS = STATES + thruster_columns(3)  # the Dagon log's inputs
COLUMNS = INPUTS + TARGETS
ENV_VAR = "AUV_DAGON_CSV"
THRUSTER_KINDS = ("commands", "speeds")  # what a log's th columns hold (the ``thrusters`` preamble key)


class DataError(ValueError):
    """A data file cannot be used; the message names the file, line and column."""


@dataclass(frozen=True)
class Dataset:
    """X [T, 3 + N] = (u, v, r, th1, ..., thN), Y [T, 3] = (udot, vdot, rdot), in file order."""

    X: np.ndarray
    Y: np.ndarray
    source: str

    @property
    def n_thrusters(self) -> int:
        return self.X.shape[1] - 3

    def __len__(self) -> int:
        return len(self.X)

    def rows(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.X[idx], self.Y[idx]


def resolve_path(path: str | os.PathLike | None) -> Path:
    """The given path, else ``$AUV_DAGON_CSV``; a DataError when neither names a file."""
    if path is None or str(path) == "":
        env = os.environ.get(ENV_VAR)
        if not env:
            raise DataError(f"no data file: pass --data PATH or set {ENV_VAR}")
        path = env
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such file")
    return p


def load_csv(path: str | os.PathLike | None = None, columns: tuple[str, ...] = COLUMNS) -> dict[str, np.ndarray]:
    """Read the named columns of a CSV file as float64 arrays [N], validating every cell.

    Files as common tools export them are read as they are: a UTF-8 byte-order mark, CRLF line ends,
    blank lines (inside or at the end: they are not rows). Error messages give the file's own line
    numbers."""
    p = resolve_path(path)
    try:
        with open(p, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            lines = [(reader.line_num, row) for row in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DataError(f"{p}: cannot read: {exc}") from None
    lines = [(n, row) for n, row in lines if any(c.strip() for c in row)]  # blank lines are not rows
    while lines and lines[0][1][0].lstrip().startswith("#"):  # the preamble (read_metadata)
        lines = lines[1:]
    if not lines:
        raise DataError(f"{p}: empty file (expected a header with columns {', '.join(columns)})")
    head_line, head = lines[0]
    header = [h.strip() for h in head]
    dup = sorted({h for h in header if header.count(h) > 1 and h in columns})
    if dup:
        raise DataError(f"{p}:{head_line}: duplicate column {dup[0]!r} in the header")
    missing = [c for c in columns if c not in header]
    if missing:
        raise DataError(
            f"{p}:{head_line}: missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)} in the header"
        )
    if len(lines) == 1:
        raise DataError(f"{p}: no data rows after the header")
    where = [header.index(c) for c in columns]
    out = np.empty((len(lines) - 1, len(columns)))
    width = len(header)
    for k, (line, row) in enumerate(lines[1:]):
        if len(row) != width:
            raise DataError(f"{p}:{line}: ragged row: {len(row)} fields, the header has {width}")
        for j, col in enumerate(where):
            cell = row[col].strip()
            try:
                value = float(cell)
            except ValueError:
                raise DataError(f"{p}:{line}:{col + 1}: column {columns[j]!r}: not a number: {cell!r}") from None
            if not math.isfinite(value):
                raise DataError(f"{p}:{line}:{col + 1}: column {columns[j]!r}: non-finite value {cell!r}")
            out[k, j] = value
    return {c: out[:, j] for j, c in enumerate(columns)}


def header_thrusters(path: str | os.PathLike | None = None) -> int:
    """The number of thruster columns in a log's header (th1 ... thN, counted from th1 up)."""
    p = resolve_path(path)
    try:
        with open(p, newline="", encoding="utf-8-sig") as f:
            rows = csv.reader(f)
            real = (row for row in rows if any(c.strip() for c in row) and not row[0].lstrip().startswith("#"))
            head = next(real, [])
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DataError(f"{p}: cannot read: {exc}") from None
    names = {h.strip() for h in head}
    n = 0
    while f"th{n + 1}" in names:
        n += 1
    return n


def read_metadata(path: str | os.PathLike | None = None) -> dict[str, str]:
    """The ``# key: value`` lines before a log's header (empty for a log without them). Known keys are
    checked: ``thrusters`` must be one of THRUSTER_KINDS and ``t0`` a finite number (a DataError naming
    the file and line)."""
    p = resolve_path(path)
    out: dict[str, str] = {}
    try:
        with open(p, encoding="utf-8-sig") as f:
            for k, line in enumerate(f, start=1):
                text = line.strip()
                if not text:
                    continue
                if not text.startswith("#"):
                    break
                key, sep, value = text[1:].partition(":")
                if not sep:
                    continue  # a plain comment
                key, value = key.strip(), value.strip()
                if key == "thrusters" and value not in THRUSTER_KINDS:
                    raise DataError(f"{p}:{k}: thrusters: expected one of {', '.join(THRUSTER_KINDS)}, got {value!r}")
                if key == "t0":
                    try:
                        ok = math.isfinite(float(value))
                    except ValueError:
                        ok = False
                    if not ok:
                        raise DataError(f"{p}:{k}: t0: expected seconds since the UNIX epoch, got {value!r}")
                out[key] = value
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{p}: cannot read: {exc}") from None
    return out


def thruster_kind(path: str | os.PathLike | None = None) -> str:
    """What a log's thruster columns hold: ``commands`` or ``speeds`` (the default, without a preamble)."""
    return read_metadata(path).get("thrusters", "speeds")


def time_origin(path: str | os.PathLike | None = None) -> float:
    """The recording's clock at the log's t = 0 [s since the epoch]; 0.0 when the log does not say."""
    return float(read_metadata(path).get("t0", 0.0))


def load_dagon(path: str | os.PathLike | None = None, n_thrusters: int | None = None) -> Dataset:
    """Load a log in this project's layout (the real Dagon log, one written by ``auv simulate`` or by
    ``auv ingest``). ``n_thrusters``: the vehicle's N, checked against the header (default: the
    header's)."""
    n = header_thrusters(path)
    if n_thrusters is not None and n != n_thrusters:
        p = resolve_path(path)
        which = " (the default vehicle, Dagon, unless --vehicle named another)" if n_thrusters == 3 else ""
        raise DataError(f"{p}: the header has {n} thruster columns (th1..th{n}), the vehicle {n_thrusters}{which}")
    cols = load_csv(path, columns(max(n, 1)))
    X = np.stack([cols[c] for c in STATES + thruster_columns(max(n, 1))], axis=1)
    Y = np.stack([cols[c] for c in TARGETS], axis=1)
    return Dataset(X=X, Y=Y, source=str(resolve_path(path)))


# -- splits --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Split:
    """Row indices (into the file, increasing: time order kept) of train [6940], val, test."""

    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    name: str


SPLITS: Registry = Registry("split")


@SPLITS.register("subsampled_sequential")
def subsampled_sequential(n: int) -> Split:
    """The paper's split: test = every 5th row from index 1; of the rest, val = every 4th from 1."""
    idx = np.arange(n)
    test = idx[1::5]
    rest = np.delete(idx, test)
    val = rest[1::4]
    train = np.delete(rest, np.arange(1, len(rest), 4))
    return Split(train=train, val=val, test=test, name="subsampled_sequential")


@SPLITS.register("sequential")
def sequential(n: int, fractions: tuple[float, float] = (0.6, 0.2)) -> Split:
    """Contiguous blocks in time: the first 60% train, the next 20% val, the last 20% test."""
    a = int(round(n * fractions[0]))
    b = a + int(round(n * fractions[1]))
    idx = np.arange(n)
    return Split(train=idx[:a], val=idx[a:b], test=idx[b:], name="sequential")


def make_split(name: str, n: int) -> Split:
    return SPLITS.create(name, n)


# -- sampling period -----------------------------------------------------------------------------
@dataclass(frozen=True)
class SamplingPeriod:
    """Least-squares dt per axis from central differences of (u, v, r) against (udot, vdot, rdot)."""

    per_axis: dict[str, float]

    @property
    def dt(self) -> float:
        """The median over the axes (0.252 s on the Dagon log)."""
        return float(np.median(list(self.per_axis.values())))


def estimate_sampling_period(data: Dataset) -> SamplingPeriod:
    """dt minimising sum (x[k+1] - x[k-1] - 2 dt xdot[k])^2 for each velocity axis."""
    if len(data) < 3:
        raise DataError(f"{data.source}: need at least 3 rows to estimate the sampling period")
    per = {}
    for j, name in enumerate(("u", "v", "r")):
        dx = (data.X[2:, j] - data.X[:-2, j]) / 2.0
        a = data.Y[1:-1, j]
        denom = float(a @ a)
        per[name] = float(dx @ a / denom) if denom > 0 else float("nan")
    return SamplingPeriod(per_axis=per)
