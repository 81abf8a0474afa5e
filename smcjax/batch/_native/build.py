"""Compile generated C with the system compiler, cache the shared library, call it from JAX.

:func:`load` builds ``cc -O3 -march=native -fno-math-errno -fno-trapping-math -fopenmp-simd -ffp-contract=off -shared``
(no ``-ffast-math``: IEEE results, NaN and infinities kept; ``-ffp-contract=off``: no fused
multiply-adds XLA would not make), cached under a key of what the source is generated from (the
per-draw step's jaxpr), so a later process skips the scalarisation, the code generation and the
compiler (the source is kept beside the library as ``step-<key>.c``; linked to
glibc's vector math library ``libmvec`` where the source declares it; without it if that link
fails), under ``$SMCJAX_NATIVE_DIR`` (default: the user cache folder,
``$XDG_CACHE_HOME/smcjax/native`` or ``~/.cache/smcjax/native``), and returns the ``ctypes``
entry point.  :func:`run_steps` calls it from inside a jitted computation through
``jax.pure_callback`` (the whole loop in one call, its lanes split over one thread per core:
``ctypes`` releases the GIL).  :func:`compiler` is None where no C
compiler exists; the caller then keeps the XLA loop.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from smcjax.batch._native.codegen import BLOCK

FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-fopenmp-simd", "-ffp-contract=off",
         "-fPIC", "-shared")
_LOCK = threading.Lock()


class BuildError(RuntimeError):
    """The C compiler rejected the generated source (the message holds its output)."""


def compiler() -> str | None:
    """``$CC`` if set (and found), else ``cc`` on PATH, else None."""
    cc = os.environ.get("CC")
    return shutil.which(cc) if cc else shutil.which("cc")


def cache_dir() -> str:
    root = os.environ.get("SMCJAX_NATIVE_DIR")
    if root:
        return root
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "smcjax", "native")


def _compile(cc: str, src_path: str, out: str, libs: tuple[str, ...]) -> subprocess.CompletedProcess:
    return subprocess.run([cc, *FLAGS, "-o", out, src_path, *libs, "-lm"], capture_output=True, text=True)


def library_path(key: str) -> str | None:
    """The cached library for ``key`` (a digest of what the source is generated from), or None."""
    cc = compiler()
    if cc is None:
        return None
    digest = hashlib.sha256((key + repr((cc, FLAGS))).encode()).hexdigest()[:24]
    return os.path.join(cache_dir(), f"step-{digest}.so")


@functools.lru_cache(maxsize=64)
def _entry(lib: str):
    return ctypes.CDLL(lib).smcjax_run


def load(key: str, sources: Callable[[], tuple[str, str]]):
    """The ``smcjax_run`` entry point cached for ``key``; on a miss ``sources()`` gives the C source
    and the same without libmvec (built when linking ``-lmvec`` fails), compiled and stored.
    Raises :class:`BuildError`."""
    cc = compiler()
    if cc is None:
        raise BuildError("no C compiler (`cc` not on PATH and $CC unset)")
    lib = library_path(key)
    os.makedirs(os.path.dirname(lib), exist_ok=True)
    with _LOCK:
        if not os.path.exists(lib):
            source, fallback_source = sources()
            with tempfile.TemporaryDirectory(prefix="smcjax-native-") as tmp:
                src = os.path.join(tmp, "step.c")
                with open(src, "w") as f:
                    f.write(source)
                part = os.path.join(tmp, "step.so")
                proc = _compile(cc, src, part, ("-lmvec",))
                if proc.returncode != 0 and fallback_source is not None:
                    with open(src, "w") as f:
                        f.write(fallback_source)
                    proc = _compile(cc, src, part, ())
                if proc.returncode != 0:
                    raise BuildError(f"{cc} failed on the generated step:\n{proc.stderr[-2000:]}")
                os.replace(src, lib[:-3] + ".c")  # kept beside the library, for reading
                os.replace(part, lib)
        fn = _entry(lib)
    fn.restype = None
    fn.argtypes = [ctypes.c_int64] * 5 + [ctypes.c_void_p, ctypes.c_void_p]
    return fn


def _threads() -> int:
    """Threads per call: the cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@functools.lru_cache(maxsize=1)
def _pool() -> concurrent.futures.ThreadPoolExecutor:
    """One pool for every call (several host devices' calls share its threads)."""
    return concurrent.futures.ThreadPoolExecutor(max_workers=_threads(), thread_name_prefix="smcjax-native")


def run_steps(fn, params: jax.Array, carry: jax.Array, k0: int, k1: int) -> jax.Array:
    """Steps k0 … k1 − 1 of the compiled loop on the (scalars, lanes) float64 arrays ``params``
    and ``carry`` (lanes padded to a multiple of :data:`BLOCK` by repeating the last lane);
    returns the new carry.  Runs on the host through ``jax.pure_callback``."""
    lanes = carry.shape[1]
    pad = (-lanes) % BLOCK

    def padded(x):
        return jnp.concatenate([x, jnp.repeat(x[:, -1:], pad, axis=1)], axis=1) if pad else x

    def host(p, s):
        p = np.ascontiguousarray(p, dtype=np.float64)
        s = np.array(s, dtype=np.float64, order="C", copy=True)
        n = s.shape[1]
        blocks = n // BLOCK
        parts = max(1, min(_threads(), blocks))
        cuts = [BLOCK * (blocks * i // parts) for i in range(parts + 1)]
        jobs = [(cuts[i], cuts[i + 1]) for i in range(parts) if cuts[i + 1] > cuts[i]]
        if len(jobs) == 1:
            fn(n, 0, n, int(k0), int(k1), p.ctypes.data, s.ctypes.data)
        else:  # ctypes releases the GIL: the ranges run on all cores
            list(_pool().map(lambda r: fn(n, r[0], r[1], int(k0), int(k1), p.ctypes.data, s.ctypes.data), jobs))
        return s

    p, s = padded(params), padded(carry)
    out = jax.pure_callback(host, jax.ShapeDtypeStruct(s.shape, jnp.float64), p, s, vmap_method="sequential")
    return out[:, :lanes]


__all__ = ["FLAGS", "BuildError", "cache_dir", "compiler", "library_path", "load", "run_steps"]
