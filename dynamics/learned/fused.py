"""The fused training engine: one C call per fit instead of ~20 torch kernels per mini-batch.

A training step of these nets (2x32, batch 16; batch 1 in much of the paper's search) is small enough
that torch's per-kernel cost dominates it. ``_fused.c`` runs a whole fit of a dense ReLU ensemble
(each epoch's shuffle, forward, residual, backward and Adam, and early stopping) member by member in
register-tiled loops, and scores the ensemble's mean on a test set (``Scorer``). It is compiled on first use with
the system's C compiler (``$CC``, else ``cc``) and cached under ``$AUV_CACHE_DIR`` (default
``~/.cache/auv-online-mpc``), keyed by the source, the compiler and the CPU.

Its numbers agree with the torch engine to float32 rounding (a different summation order), not bit
for bit; each member is computed alone, so a run gives the same bits inside a batch or alone.
``ModelConfig.engine = "fused"`` (``--engine fused``) selects it; "torch" stays the default.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import torch

ENGINES = ("torch", "fused")
_SOURCE = Path(__file__).with_name("_fused.c")
_FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-ffp-contract=off", "-fPIC", "-shared", "-std=c11")
_lib: ctypes.CDLL | None = None


class FusedUnavailable(RuntimeError):
    """The fused engine cannot be built here (no C compiler, or it failed)."""


def _compiler() -> str:
    cc = os.environ.get("CC") or "cc"
    path = shutil.which(cc)
    if path is None:
        raise FusedUnavailable(f"the fused engine needs a C compiler, {cc!r} not found (set $CC, or --engine torch)")
    return path


def _cpu_key() -> str:
    try:
        flags = next((ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")), "")
    except OSError:
        flags = ""
    return flags or platform.processor() or platform.machine()


def library_path() -> Path:
    cc = _compiler()
    key = hashlib.sha256(
        b"\0".join([_SOURCE.read_bytes(), cc.encode(), " ".join(_FLAGS).encode(), _cpu_key().encode()])
    ).hexdigest()[:16]
    root = Path(os.environ.get("AUV_CACHE_DIR") or Path.home() / ".cache" / "auv-online-mpc")
    return root / f"fused-{key}.so"


def compile_library(source: Path, dest: Path) -> None:
    """Compile a version of ``_fused.c`` into the shared library ``dest`` (atomically: concurrent
    workers building the same library are safe)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=dest.parent)
    os.close(fd)
    try:
        done = subprocess.run(
            [_compiler(), *_FLAGS, str(source), "-o", tmp, "-lm"], capture_output=True, text=True, check=False
        )
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["no message"])[-1]
            raise FusedUnavailable(f"the fused engine did not compile: {last}")
        os.replace(tmp, dest)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def open_library(path: Path) -> ctypes.CDLL:
    """A compiled library with its functions' signatures (an older version may lack the newer ones)."""
    lib = ctypes.CDLL(str(path))
    p, i64, f64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
    f32 = ctypes.c_float
    epoch_args: list = [i64, i64, p, p, p, p, p, p, i64, i64, i64, p, p, f64, f64, f64, p, f32, p]
    fit_args: list = [i64, i64, p, p, p, p, p, p, i64, i64, i64, p, f64, f64, f64, f32, i64, i64] + [p] * 11
    lib.auv_fused_epoch.argtypes = epoch_args
    lib.auv_fused_epoch.restype = ctypes.c_int
    if hasattr(lib, "auv_fused_fit"):
        lib.auv_fused_predict.argtypes = [i64, i64, p, p, p, i64, p, p]
        lib.auv_fused_predict.restype = ctypes.c_int
        lib.auv_fused_fit.argtypes = fit_args
        lib.auv_fused_fit.restype = ctypes.c_int
        lib.auv_mt_uniform.argtypes = [p, p, p, i64, p]
        lib.auv_mt_uniform.restype = ctypes.c_int
    if hasattr(lib, "auv_fused_fit_anchored"):
        lib.auv_fused_epoch_anchored.argtypes = [*epoch_args, p, p]
        lib.auv_fused_epoch_anchored.restype = ctypes.c_int
        lib.auv_fused_fit_anchored.argtypes = [*fit_args, p, p]
        lib.auv_fused_fit_anchored.restype = ctypes.c_int
    if hasattr(lib, "auv_fused_score"):
        lib.auv_fused_score.argtypes = [i64, i64, p, p, p, i64, p, p, p, p, p]
        lib.auv_fused_score.restype = ctypes.c_int
    return lib


def load() -> ctypes.CDLL:
    """The compiled library (built once per machine and source, atomically: concurrent workers are safe)."""
    global _lib
    if _lib is not None:
        return _lib
    path = library_path()
    if not path.exists():
        compile_library(_SOURCE, path)
    _lib = open_library(path)
    return _lib


def check(engine: str) -> None:
    """Raise ValueError for an unknown engine, FusedUnavailable when "fused" cannot be built here."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if engine == "fused":
        load()


def _params(dims: list[int]) -> int:
    """Parameters of one member: each layer's weights and biases."""
    return sum(a * b + b for a, b in zip(dims[:-1], dims[1:]))


def _ptr(t: torch.Tensor, dtype: torch.dtype = torch.float32) -> int:
    if t.dtype != dtype or not t.is_contiguous():
        raise ValueError(f"fused epoch: expected a contiguous {dtype} tensor, got {t.dtype} {tuple(t.shape)}")
    return t.data_ptr()


class Epochs:
    """The fused epoch bound to one fit's buffers: the pointers, sizes and rates are converted once,
    each call passes only the epoch's shuffle draws and which members train (the buffers must stay
    where they are, and are updated in place). Arguments as :func:`epoch`'s; ``anchor`` and
    ``anchor_rate`` (both or neither, theta's layout): after each Adam step theta -= min(1, rate *
    anchor_rate) (theta - anchor), rate the step's Adam step size (``Trainer.set_anchor``)."""

    def __init__(
        self,
        dims: list[int],
        members: int,
        theta: torch.Tensor,
        m: torch.Tensor,
        v: torch.Tensor,
        x: torch.Tensor,
        y: torch.Tensor,
        bs: int,
        steps: torch.Tensor,
        lr: float,
        betas: tuple[float, float],
        eps: float,
        group: int | None = None,
        lib: ctypes.CDLL | None = None,
        anchor: torch.Tensor | None = None,
        anchor_rate: torch.Tensor | None = None,
    ) -> None:
        self.lib = load() if lib is None else lib  # lib: another build of _fused.c (bench/bench_fused.py)
        n = x.shape[-2]
        blocks = 0 if x.ndim == 2 else (int(group) if group is not None else 1)
        if blocks and x.shape[0] * blocks != members:
            raise ValueError(f"fused epoch: {x.shape[0]} data blocks for {members} members in groups of {blocks}")
        if steps.shape != (members,):
            raise ValueError(f"fused epoch: steps [{members}] expected")
        size = members * _params(dims)
        if any(t.numel() != size for t in (theta, m, v)):
            raise ValueError(f"fused epoch: theta, m and v need {size} elements for {members} members of {dims}")
        if x.shape[-1] != dims[0] or y.shape[-1] != dims[-1] or y.shape[:-1] != x.shape[:-1]:
            raise ValueError(f"fused epoch: x [..., N, {dims[0]}] and y [..., N, {dims[-1]}] of the same N expected")
        if (anchor is None) != (anchor_rate is None):
            raise ValueError("fused epoch: anchor and anchor_rate go together")
        if anchor is not None and any(t.numel() != size for t in (anchor, anchor_rate)):  # type: ignore[union-attr]
            raise ValueError(f"fused epoch: anchor and anchor_rate need {size} elements")
        self.members, self.n = members, n
        self._keep = (theta, m, v, x, y, steps, anchor, anchor_rate)  # the buffers pointed into stay alive
        # () without an anchor: the plain entry points (an older build of the library has only those)
        self._anchor = () if anchor is None else (_ptr(anchor), _ptr(anchor_rate))  # type: ignore[arg-type]
        if self._anchor and not hasattr(self.lib, "auv_fused_fit_anchored"):
            raise ValueError("fused epoch: this build of the library has no anchored epoch")
        self._epoch = self.lib.auv_fused_epoch_anchored if self._anchor else self.lib.auv_fused_epoch
        self._dims = np.asarray(dims, dtype=np.int64)
        self.loss = np.zeros(members, dtype=np.float64)
        self.active = np.zeros(members, dtype=np.uint8)
        self._head = (members, len(dims) - 1, self._dims.ctypes.data, _ptr(theta), _ptr(m), _ptr(v), _ptr(x), _ptr(y))
        self._mid = (blocks, n, int(bs))
        self._steps = _ptr(steps, torch.float64)
        self._rates = (float(lr), float(betas[0]), float(betas[1]))
        self._active_ptr, self._eps, self._loss_ptr = self.active.ctypes.data, float(eps), self.loss.ctypes.data

    def __call__(self, keys: torch.Tensor, active: np.ndarray | torch.Tensor) -> np.ndarray:
        """One epoch: keys [members, n] float32 (see :func:`epoch`), active [members] (truthy: trains).
        Returns each member's epoch loss, [members] float64 (a buffer reused by the next call)."""
        if keys.shape != (self.members, self.n):
            raise ValueError(f"fused epoch: keys [{self.members}, {self.n}] expected, got {tuple(keys.shape)}")
        if isinstance(active, torch.Tensor):
            active = active.numpy()
        self.active[:] = active != 0
        self.loss[:] = 0.0
        rc = self._epoch(
            *self._head,
            *self._mid,
            _ptr(keys),
            self._steps,
            *self._rates,
            self._active_ptr,
            self._eps,
            self._loss_ptr,
            *self._anchor,
        )
        if rc != 0:
            raise RuntimeError(f"fused epoch failed (code {rc})")
        return self.loss


# torch.Generator.get_state() of a CPU generator: the seed (8 bytes), left (int32), seeded (int32),
# next (uint64), then the 624 words of the Mersenne twister, one per uint64, then the normal sampler's
# cache (untouched here)
_MT_LEFT, _MT_NEXT, _MT_STATE = slice(8, 12), slice(16, 24), slice(24, 24 + 624 * 8)


class Twister:
    """A torch CPU generator's Mersenne twister, taken out to draw in C and put back after: the
    generator then stands where torch.rand's own draws would have left it."""

    def __init__(self, gen: torch.Generator) -> None:
        self.gen = gen
        self.raw = gen.get_state().numpy().copy()
        if len(self.raw) < _MT_STATE.stop:
            raise ValueError(f"fused engine: unexpected generator state of {len(self.raw)} bytes")
        self.state = self.raw[_MT_STATE].view(np.uint64).astype(np.uint32)
        self.left = np.frombuffer(self.raw[_MT_LEFT].tobytes(), dtype=np.int32).copy()
        self.next = np.frombuffer(self.raw[_MT_NEXT].tobytes(), dtype=np.uint64).copy()

    def uniform(self, n: int) -> np.ndarray:
        """n float32 draws, as torch.rand(n, generator=gen) gives them (for tests)."""
        out = np.empty(n, dtype=np.float32)
        load().auv_mt_uniform(self.state.ctypes.data, self.left.ctypes.data, self.next.ctypes.data, n, out.ctypes.data)
        return out

    def put_back(self) -> None:
        self.raw[_MT_STATE] = self.state.astype(np.uint64).view(np.uint8)
        self.raw[_MT_LEFT] = self.left.view(np.uint8)
        self.raw[_MT_NEXT] = self.next.view(np.uint8)
        self.gen.set_state(torch.from_numpy(self.raw))


def fit(
    run: Epochs, gen: torch.Generator, max_epochs: int, patience: int, running: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A whole fit of the members ``running`` (bool [E]) in one call: the epochs of ``run`` (its
    buffers, in place) with their shuffles drawn from ``gen`` as torch.rand would, until Keras's
    early stopping (patience ``patience``) has stopped every member or ``max_epochs`` are done.
    Returns (epochs [E] int64, last loss [E] float64, diverged [E] bool, each diverged member's
    loss [E] float64): the members that diverged are frozen from that epoch and the caller rolls
    them back; the generator ends as after the same torch.rand calls."""
    e, n = run.members, run.n
    tw = Twister(gen)
    best = np.full(e, np.inf)
    wait = np.zeros(e, dtype=np.int64)
    epochs = np.zeros(e, dtype=np.int64)
    last = np.full(e, np.nan)
    run_mask = np.asarray(running, dtype=np.uint8).copy()
    diverged = np.zeros(e, dtype=np.uint8)
    keys = np.empty(e * n, dtype=np.float32)
    run.loss[:] = 0.0
    ptrs = [a.ctypes.data for a in (tw.state, tw.left, tw.next, best, wait, epochs, last, run_mask, diverged, keys)]
    call = run.lib.auv_fused_fit_anchored if run._anchor else run.lib.auv_fused_fit
    rc = call(
        *run._head,
        *run._mid,
        run._steps,
        *run._rates,
        run._eps,
        int(max_epochs),
        int(patience),
        *ptrs,
        run._loss_ptr,
        *run._anchor,
    )
    tw.put_back()
    if rc != 0:
        raise RuntimeError(f"fused fit failed (code {rc})")
    return epochs, last, diverged.astype(bool), run.loss.copy()


def epoch(
    dims: list[int],
    members: int,
    theta: torch.Tensor,
    m: torch.Tensor,
    v: torch.Tensor,
    x: torch.Tensor,
    y: torch.Tensor,
    bs: int,
    keys: torch.Tensor,
    steps: torch.Tensor,
    lr: float,
    betas: tuple[float, float],
    active: torch.Tensor,
    eps: float,
    group: int | None = None,
) -> torch.Tensor:
    """One epoch of ``members`` dense ReLU MLPs of layer sizes ``dims``, in place on the flat
    parameter-major theta, m, v [members * P]. x [N, in], y [N, out] shared by all, or x [B, N, in],
    y [B, N, out] with member e training on block e // group (default group 1: each its own points);
    keys [E, N] float32: each member visits its points in increasing key (the draws
    whose argsort is Trainer._fit's shuffle); steps [E] float64: each member's Adam step count
    before the epoch (not updated here); active [E] bool: the members to train. Returns each
    member's mean squared residual over the epoch, [E] float64 (the early-stopping loss)."""
    if active.shape != (members,):
        raise ValueError(f"fused epoch: keys [{members}, {x.shape[-2]}], steps and active [{members}] expected")
    run = Epochs(dims, members, theta, m, v, x, y, bs, steps, lr, betas, eps, group)
    return torch.from_numpy(run(keys, active.to(torch.uint8)).copy())


def predict(dims: list[int], members: int, theta: torch.Tensor, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ensemble's mean and population std over its ``members`` dense ReLU MLPs of layer sizes
    ``dims`` (flat parameter-major theta [members * P]) for the rows x [N, in]: two float32 arrays
    [N, out], in the units the nets compute in."""
    lib = load()
    xc = np.ascontiguousarray(x, dtype=np.float32)
    if xc.ndim != 2 or xc.shape[1] != dims[0]:
        raise ValueError(f"fused predict: x must be [N, {dims[0]}], got {list(xc.shape)}")
    if theta.numel() != members * _params(dims):
        raise ValueError(f"fused predict: theta needs {members * _params(dims)} elements for {members} members")
    n, d_out = xc.shape[0], dims[-1]
    mean = np.empty((n, d_out), dtype=np.float32)
    std = np.empty((n, d_out), dtype=np.float32)
    dims_a = np.asarray(dims, dtype=np.int64)
    rc = lib.auv_fused_predict(
        members, len(dims) - 1, dims_a.ctypes.data, _ptr(theta), xc.ctypes.data, n, mean.ctypes.data, std.ctypes.data
    )
    if rc != 0:
        raise RuntimeError(f"fused predict failed (code {rc})")
    return mean, std


class Scorer:
    """The test-set score of an ensemble's mean prediction, one C call each time: bound once to the
    rows ``x`` [N, in] (already in the nets' input units) and targets ``y`` [N, out] (the data's
    units), the nets' output scaling (``y_mean + y_std * out``) and the parameter buffer ``theta``
    (read at each call, so the weights may change in place between calls). Returns (MSE, R²) as
    dynamics.metrics computes them from the same prediction, bit for bit, or (NaN, NaN) when a
    prediction is not finite (any number of outputs: numpy sums a single one pairwise, the C code too)."""

    def __init__(
        self,
        dims: list[int],
        members: int,
        theta: torch.Tensor,
        x: np.ndarray,
        y: np.ndarray,
        y_mean: np.ndarray,
        y_std: np.ndarray,
    ) -> None:
        self.lib = load()
        self.x = np.ascontiguousarray(x, dtype=np.float32)
        self.y = np.ascontiguousarray(y, dtype=np.float64)
        d_out = dims[-1]
        if self.x.ndim != 2 or self.x.shape[1] != dims[0] or len(self.x) < 1:
            raise ValueError(f"fused score: x must be [N >= 1, {dims[0]}], got {list(self.x.shape)}")
        if self.y.shape != (len(self.x), d_out):
            raise ValueError(f"fused score: y must be [{len(self.x)}, {d_out}], got {list(self.y.shape)}")
        if theta.numel() != members * _params(dims):
            raise ValueError(f"fused score: theta needs {members * _params(dims)} elements for {members} members")
        self.y_mean = np.ascontiguousarray(np.broadcast_to(y_mean, (d_out,)), dtype=np.float64)
        self.y_std = np.ascontiguousarray(np.broadcast_to(y_std, (d_out,)), dtype=np.float64)
        ss_tot = np.sum((self.y - self.y.mean(axis=0)) ** 2, axis=0)  # as metrics.r2_per_output
        self.ss_tot = np.where(ss_tot > 0, ss_tot, 1.0)
        self.theta = theta
        self.sse = np.zeros(d_out)
        self.mse = np.zeros(1)
        self.members, self._dims = members, np.asarray(dims, dtype=np.int64)

    def __call__(self) -> tuple[float, float]:
        rc = self.lib.auv_fused_score(
            self.members, len(self._dims) - 1, self._dims.ctypes.data, _ptr(self.theta), self.x.ctypes.data,
            len(self.x), self.y.ctypes.data, self.y_mean.ctypes.data, self.y_std.ctypes.data, self.sse.ctypes.data,
            self.mse.ctypes.data,
        )  # fmt: skip
        if rc == 3:
            return float("nan"), float("nan")
        if rc != 0:
            raise RuntimeError(f"fused score failed (code {rc})")
        return float(self.mse[0]), float(np.mean(1.0 - self.sse / self.ss_tot))
