"""Building and loading the project's C code: the training engine (``dynamics/learned/_engine.c``) and
the plant's batched periods (``dynamics/plant/_plant.c``).

Each source is compiled on first use with the system's compiler (``$CC``, else ``cc``), with ``-O3
-march=native`` and the widest vectors (retried with fewer options for a compiler that refuses one,
such as a compiler for ARM or a cross compiler), and cached under ``$AUV_CACHE_DIR`` (default
``~/.cache/auv-online-mpc``), keyed by the source, the compiler, the flags and the CPU: built once
per machine and version, atomically, so concurrent workers are safe. The code is plain C11 with GCC
and Clang vector extensions (8- and 16-lane float vectors, which the compilers lower to SSE or AVX
on x86, NEON on ARM, scalar code elsewhere); it was built and run on x86-64 and, cross-compiled, on
aarch64 under qemu. Where it cannot be built (no compiler, another compiler's dialect),
:class:`NativeUnavailable` says why and the caller falls back to its numpy or torch code.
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

_FLAGS = ("-O3", "-fno-math-errno", "-fPIC", "-shared", "-std=c11")
# Tried in order: the CPU's own instructions with its widest vectors (x86 compilers otherwise keep
# AVX-512 machines at 256-bit vectors), then the CPU's own instructions (compilers that do not know the
# width option, such as those for ARM), then the portable baseline (a cross compiler refuses -march=native).
_TARGETS = (("-march=native", "-mprefer-vector-width=512"), ("-march=native",), ())
_loaded: dict[Path, ctypes.CDLL] = {}
_failed: dict[Path, str] = {}


class NativeUnavailable(RuntimeError):
    """A C library cannot be built or loaded here; the message says why."""


def compiler() -> str:
    cc = os.environ.get("CC") or "cc"
    path = shutil.which(cc)
    if path is None:
        raise NativeUnavailable(f"no C compiler ({cc!r} not found; set $CC)")
    return path


def _machine_key() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        flags = next((ln for ln in lines if ln.startswith(("flags", "Features"))), "")
    except OSError:
        flags = ""
    return f"{platform.machine()} {platform.processor()} {flags}"


def library_path(source: Path, cc: str, flags: tuple[str, ...] = ()) -> Path:
    key = hashlib.sha256(
        b"\0".join([source.read_bytes(), cc.encode(), " ".join(_FLAGS + flags).encode(), _machine_key().encode()])
    ).hexdigest()[:16]
    root = Path(os.environ.get("AUV_CACHE_DIR") or Path.home() / ".cache" / "auv-online-mpc")
    return root / f"{source.stem.lstrip('_')}-{key}.so"


def compile_library(source: Path, cc: str, dest: Path, flags: tuple[str, ...] = ()) -> None:
    """Compile ``source`` into ``dest`` (written atomically), natively if the compiler allows it."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=dest.parent)
    os.close(fd)
    try:
        last = "no message"
        for extra in _TARGETS:
            done = subprocess.run(
                [cc, *_FLAGS, *flags, *extra, str(source), "-o", tmp, "-lm"],
                capture_output=True,
                text=True,
                check=False,
            )
            if done.returncode == 0:
                os.replace(tmp, dest)
                return
            last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise NativeUnavailable(f"{source.name} did not compile: {last}")
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def library(source: Path, version_symbol: str, version: int, flags: tuple[str, ...] = ()) -> ctypes.CDLL:
    """The compiled ``source`` (built on first use, then cached), checked by its version function;
    raises NativeUnavailable with the reason, and remembers it for the process. ``flags``: the
    source's own (the training engine lets the compiler contract multiply-adds; the plant's periods
    do not, so that they give the same bits on every CPU, as IEEE arithmetic without reassociation
    does: its closed loops without learning are compared to the last digits)."""
    if source in _loaded:
        return _loaded[source]
    if source in _failed:
        raise NativeUnavailable(_failed[source])
    try:
        cc = compiler()
        path = library_path(source, cc, flags)
        if not path.exists():
            compile_library(source, cc, path, flags)
        lib = ctypes.CDLL(str(path))
        if getattr(lib, version_symbol)() != version:
            raise NativeUnavailable(f"{path}: a library of another version")
    except (NativeUnavailable, OSError) as exc:
        _failed[source] = str(exc)
        raise NativeUnavailable(str(exc)) from None
    _loaded[source] = lib
    return lib


def forget() -> None:
    """Forget what was loaded or failed (tests: as a fresh process would)."""
    _loaded.clear()
    _failed.clear()
