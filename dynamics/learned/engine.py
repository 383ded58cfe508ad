"""The training engines: ``c``, whole fits and predictions of a dense ensemble in one compiled call
(``_engine.c``), and ``torch``, the reference (``training.Trainer``), which also trains dropout and
flipout. ``auto``, the default everywhere, is ``c`` where it can be built, else ``torch``.

The C library is built once per machine and cached (``dynamics.native``). Without a compiler,
``auto`` trains on torch and says so in one line; ``c`` asked for by name is an error.

The engines compute the same fits (tests/test_engine.py checks a C fit against the reference's, given
the same shuffles, to float32 rounding), but their shuffles come from different generators, so their
runs part as two seeds' would. A seed gives the same bits on one machine and engine.
"""

from __future__ import annotations

import ctypes
import sys
from pathlib import Path

import numpy as np
import torch

from .. import native

ENGINES = ("auto", "c", "torch")
_SOURCE = Path(__file__).with_name("_engine.c")
_VERSION = 1  # AUV_ENGINE_VERSION of _engine.c
EngineUnavailable = native.NativeUnavailable


_p, _i64, _f64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double


class FitArgs(ctypes.Structure):
    """``auv_fit`` of _engine.c (field for field)."""

    _fields_ = [
        ("members", _i64),
        ("layers", _i64),
        ("dims", _p),
        ("theta", _p),
        ("m", _p),
        ("v", _p),
        ("steps", _p),
        ("anchor", _p),
        ("anchor_rate", _p),
        ("x", _p),
        ("y", _p),
        ("orders", _p),
        ("n", _i64),
        ("batch", _i64),
        ("max_epochs", _i64),
        ("patience", _i64),
        ("lr", _f64),
        ("beta1", _f64),
        ("beta2", _f64),
        ("eps", _f64),
        ("seed", ctypes.c_uint64),
        ("epochs", _p),
        ("loss", _p),
        ("best", _p),
        ("wait", _p),
        ("stopped", _p),
        ("diverged", _p),
    ]


class NetArgs(ctypes.Structure):
    """``auv_net`` of _engine.c."""

    _fields_ = [("members", _i64), ("layers", _i64), ("dims", _p), ("theta", _p)]


def library() -> ctypes.CDLL:
    """The compiled engine (built on first use, then cached); raises EngineUnavailable."""
    lib = native.library(_SOURCE, "auv_engine_version", _VERSION, ("-ffp-contract=fast",))
    lib.auv_fit_run.argtypes = [ctypes.POINTER(FitArgs)]
    lib.auv_predict.argtypes = [ctypes.POINTER(NetArgs), _p, _i64, _p, _p]
    return lib


_said = False


def resolve(engine: str, quiet: bool = False) -> str:
    """The engine that will run: ``auto`` is ``c`` where it builds, else ``torch`` (with one line on
    stderr, once per process, saying so and why); ``c`` raises EngineUnavailable where it cannot."""
    global _said
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if engine == "torch":
        return "torch"
    try:
        library()
        return "c"
    except EngineUnavailable as exc:
        if engine == "c":
            raise
        if not _said and not quiet:
            print(f"auv: training on the torch engine: the C engine is unavailable here ({exc})", file=sys.stderr)
            _said = True
        return "torch"


def _ptr(t: torch.Tensor | np.ndarray | None, dtype=torch.float32) -> int | None:
    if t is None:
        return None
    if isinstance(t, np.ndarray):
        return t.ctypes.data
    if t.dtype != dtype or not t.is_contiguous():
        raise ValueError(f"C engine: expected a contiguous {dtype} tensor, got {t.dtype} {tuple(t.shape)}")
    return t.data_ptr()


class Stopping:
    """Each member's early stopping [E], carried across the calls of one fit: epochs trained, last
    finite loss, best loss, epochs since it improved, stopped, diverged (in the last call)."""

    def __init__(self, members: int) -> None:
        self.epochs = np.zeros(members, dtype=np.int64)
        self.loss = np.full(members, np.nan)
        self.best = np.full(members, np.inf)
        self.wait = np.zeros(members, dtype=np.int64)
        self.stopped = np.zeros(members, dtype=np.uint8)
        self.diverged = np.zeros(members, dtype=np.uint8)


def fit(
    dims: list[int],
    members: int,
    theta: torch.Tensor,
    m: torch.Tensor,
    v: torch.Tensor,
    steps: torch.Tensor,
    x: torch.Tensor,
    y: torch.Tensor,
    state: Stopping,
    *,
    batch: int,
    epochs: int,
    patience: int,
    lr: float,
    betas: tuple[float, float],
    eps: float,
    seed: int,
    anchor: torch.Tensor | None = None,
    anchor_rate: torch.Tensor | None = None,
    orders: np.ndarray | None = None,
) -> None:
    """Up to ``epochs`` epochs of the members not ``state.stopped`` of ``members`` dense ReLU MLPs of
    layer sizes ``dims``, in place on the flat parameter-major theta, m, v [members * P] (float32),
    the step counts steps [members] (float64) and ``state``, on x [n, in], y [n, out] (float32,
    contiguous). ``orders`` [epochs, members, n] int32 fixes every epoch's visiting order (tests);
    otherwise each member shuffles from ``seed``. A member whose loss or weights go non-finite is
    restored to its state at the start of the call and marked stopped and diverged."""
    lib = library()
    P = sum(a * b + b for a, b in zip(dims[:-1], dims[1:]))
    if any(t.numel() != members * P for t in (theta, m, v)) or steps.shape != (members,):
        raise ValueError(f"C engine: theta, m, v need {members * P} elements and steps {members}")
    if x.ndim != 2 or x.shape[1] != dims[0] or y.shape != (x.shape[0], dims[-1]):
        raise ValueError(f"C engine: x [n, {dims[0]}] and y [n, {dims[-1]}] expected")
    if orders is not None:
        orders = np.ascontiguousarray(orders, dtype=np.int32)
        if orders.shape != (epochs, members, x.shape[0]):
            raise ValueError(f"C engine: orders [{epochs}, {members}, {x.shape[0]}] expected")
    dims_a = np.asarray(dims, dtype=np.int64)
    state.diverged[:] = 0
    st = state
    args = FitArgs(
        members, len(dims) - 1, dims_a.ctypes.data, _ptr(theta), _ptr(m), _ptr(v), _ptr(steps, torch.float64),
        _ptr(anchor), _ptr(anchor_rate), _ptr(x), _ptr(y), _ptr(orders), x.shape[0], int(batch), int(epochs),
        int(patience), float(lr), float(betas[0]), float(betas[1]), float(eps), int(seed) % 2**64,
        *(a.ctypes.data for a in (st.epochs, st.loss, st.best, st.wait, st.stopped, st.diverged)),
    )  # fmt: skip
    rc = lib.auv_fit_run(ctypes.byref(args))
    if rc != 0:
        raise RuntimeError(f"C engine: fit failed (code {rc})")


def predict(dims: list[int], members: int, theta: torch.Tensor, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ensemble's mean and population std over its members for the rows x [n, in] (in the units
    the nets compute in): two float32 arrays [n, out]."""
    lib = library()
    xc = np.ascontiguousarray(x, dtype=np.float32)
    if xc.ndim != 2 or xc.shape[1] != dims[0]:
        raise ValueError(f"C engine: x must be [n, {dims[0]}], got {list(xc.shape)}")
    mean = np.empty((xc.shape[0], dims[-1]), dtype=np.float32)
    std = np.empty_like(mean)
    dims_a = np.asarray(dims, dtype=np.int64)
    net = NetArgs(members, len(dims) - 1, dims_a.ctypes.data, _ptr(theta))
    rc = lib.auv_predict(ctypes.byref(net), xc.ctypes.data, xc.shape[0], mean.ctypes.data, std.ctypes.data)
    if rc != 0:
        raise RuntimeError(f"C engine: predict failed (code {rc})")
    return mean, std
