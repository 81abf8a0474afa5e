"""The C peer: the paper's closed loops as a plain scalar C program, one process per core.

``closed_loop.c`` (next to this file) integrates, per draw of the actual parameters, the same
closed loop as :func:`smcjax.simulate` — nominal Eq. (13) and actual Eq. (16) driven by the
FECM force Q^c of Eq. (8), the compensator u (diagonal SMC Eqs. (34)-(35), or matrix SMC Eqs.
(42), (46)-(48)), the quadratures ∫e, ΔE_i = ∫|u_i| dt (Eq. (58)), ∫e_i² dt and the running
monitors (max|e_i|, max|ė_i|, max|u_i|, Σ|Δu_i|, max‖δq̈‖∞ of Eq. (20)) — written from the
paper's formulas with scalar arithmetic (see the C file's header for the equations, the
Dormand–Prince 5(4) fixed-step grid and the diffrax-equivalent adaptive controller).  Adaptive
runs take one of :data:`METHODS`: explicit DP5(4) (``"dopri5"``), the L-stable Rosenbrock
Rodas5P with smcjax's tableau and step controller and a forward-difference Jacobian
(``"rodas5p"``: the stiff peer of smcjax's adaptive kernel), or SUNDIALS CVODE's variable-order
BDF with a dense Newton solver (``"cvode-bdf"``, built with ``-DWITH_CVODE`` against the system's
SUNDIALS: Debian's ``libsundials-dev``, or ``$SUNDIALS_DIR``; :func:`cvode_available`).

This module builds it with the system C compiler (``cc -O2``, cached by source hash), splits N
draws into contiguous blocks over ``processes`` (default ``os.cpu_count()``) processes, runs them
at once and reads the metrics back.  It imports neither jax nor smcjax::

    from c_peer import available, simulate, PAPER_GAINS
    res = simulate("spherical-pendulum", "diag-smc", PAPER_GAINS["W1"],
                   {"m": [6.0], "g": [9.81], "cd": [0.47]}, t1=10.0, dt=1e-4)
    res.metrics["max_abs_error"], res.wall_s, res.traj_s

Where no C compiler exists (``shutil.which("cc")`` is None and ``$CC`` is unset),
:func:`available` is False and :func:`build` raises :class:`CompilerMissing`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCE = os.path.join(HERE, "closed_loop.c")

SYSTEMS = {"spherical-pendulum": 1, "triple-pendulum": 2}
CONTROLLERS = {"diag-smc": 1, "matrix-smc": 2}
#: the gains the C program reads, in its order (a controller ignores the ones it does not use)
GAIN_ORDER = ("b", "k", "gamma", "eps", "mu_min", "mu_max", "lambda_max", "eta")
REQUIRED_GAINS = {"diag-smc": ("b", "k", "gamma", "eps", "mu_min", "mu_max"),
                  "matrix-smc": ("b", "k", "gamma", "eps", "lambda_max")}
#: the per-draw (actual) parameters of each system, in the C program's order
PARAMS = {"spherical-pendulum": ("m", "g", "cd"), "triple-pendulum": ("m1", "m2", "m3", "g")}
#: the paper's nominal values (Sects. 4.1, 4.2)
NOMINAL = {"spherical-pendulum": {"m": 5.0, "g": 9.0, "cd": 0.6},
           "triple-pendulum": {"m1": 1.0, "m2": 2.0, "m3": 3.0, "g": 9.81}}
#: the benchmark's controller set-ups (issue 11): W1 spherical paper gains, W2/W3 triple
PAPER_GAINS = {
    "W1": {"b": 10.0, "k": 5.0, "gamma": 2.0, "eps": 1e-3, "mu_min": 0.1, "mu_max": 0.3, "eta": 0.0},
    "W2": {"b": 10.0, "k": 10.0, "gamma": 40.0, "eps": 1e-2, "lambda_max": 30.0, "eta": 50.0},
    "W3": {"b": 10.0, "k": 10.0, "gamma": 400.0, "eps": 1e-2, "lambda_max": 50.0, "eta": 50.0},
}

NOUT = 30
#: metric -> columns of an output row (the names of smcjax.closedloop.metrics.Metrics)
METRIC_COLUMNS = {
    "max_abs_error": slice(0, 3),
    "max_abs_error_rate": slice(3, 6),
    "control_cost": slice(6, 9),
    "max_abs_control": slice(9, 12),
    "total_variation": slice(12, 15),
    "integral_squared_error": slice(15, 18),
    "final_abs_error": slice(18, 21),
    "max_uncertainty_inf_norm": 21,
}
_RESID, _STEPS, _ACCEPTED, _REJECTED, _STATUS, _SECONDS, _CPU_SECONDS = 22, 24, 25, 26, 27, 28, 29
_MAGIC, _VERSION = 0x534D43504545, 1
DEFAULT_FLAGS = ("-O2",)
DEFAULT_MAX_STEPS = 10_000_000  # as smcjax.simulate for adaptive runs
INITIAL_STEPS = ("diffrax", "hairer")
#: adaptive methods -> the C program's method code (0 is the fixed-step DP5 grid)
METHODS = {"dopri5": 1, "rodas5p": 2, "cvode-bdf": 3}
CVODE_LIBS = ("-lsundials_cvodes", "-lsundials_nvecserial")
DIFFRAX_FIRST_STEP = 0.01  # diffrax 0.7.2's first step when dt0=None (see simulate's docstring)


class CompilerMissing(RuntimeError):
    """No C compiler on this machine (``cc`` not on PATH and ``$CC`` unset)."""


def compiler() -> str | None:
    """The C compiler to use: ``$CC`` if set, else ``cc`` on PATH, else None."""
    cc = os.environ.get("CC")
    return shutil.which(cc) if cc else shutil.which("cc")


def available() -> bool:
    return compiler() is not None


@dataclasses.dataclass(frozen=True)
class Build:
    path: str  # the executable
    command: tuple[str, ...]
    compile_s: float  # 0.0 when the cached binary was reused
    cached: bool


def cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or tempfile.gettempdir()
    return os.path.join(base, f"smcjax-cpeer-{os.getuid() if hasattr(os, 'getuid') else 'user'}")


def _cvode_flags() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(compile flags, link flags) of the CVODE build: ``$SUNDIALS_DIR``'s include/lib if set."""
    root = os.environ.get("SUNDIALS_DIR")
    inc = (f"-I{root}/include",) if root else ()
    lib = (f"-L{root}/lib", f"-Wl,-rpath,{root}/lib") if root else ()
    return ("-DWITH_CVODE", *inc), (*lib, *CVODE_LIBS)


def sundials_version() -> str | None:
    """SUNDIALS_VERSION from the headers the CVODE build compiles against (None if absent)."""
    root = os.environ.get("SUNDIALS_DIR")
    path = os.path.join(root or "/usr", "include", "sundials", "sundials_config.h")
    try:
        with open(path) as f:
            for line in f:
                if line.startswith("#define SUNDIALS_VERSION "):
                    return line.split(None, 2)[2].strip().strip('"')
    except OSError:
        return None
    return None


def cvode_available() -> bool:
    """True when the CVODE variant of the program compiles and links here."""
    try:
        build(cvode=True)
    except (CompilerMissing, RuntimeError):
        return False
    return True


def build(*, flags: tuple[str, ...] = DEFAULT_FLAGS, directory: str | None = None,
          force: bool = False, cvode: bool = False) -> Build:
    """Compile ``closed_loop.c`` (``cc -O2 ... -lm``) into a cache folder keyed by source + flags.

    ``force`` recompiles even when the cached binary exists (to measure the compile time);
    ``cvode``: the variant with method 3 (``-DWITH_CVODE``, linked to SUNDIALS CVODES).
    """
    cc = compiler()
    if cc is None:
        raise CompilerMissing("no C compiler: `cc` is not on PATH and $CC is unset")
    with open(SOURCE, "rb") as f:
        src = f.read()
    cflags, libs = _cvode_flags() if cvode else ((), ())
    key = hashlib.sha256(src + repr((cc, tuple(flags), cflags, libs)).encode()).hexdigest()[:16]
    directory = directory or cache_dir()
    os.makedirs(directory, exist_ok=True)
    exe = os.path.join(directory, f"closed_loop-{key}")
    cmd = (cc, *flags, *cflags, "-o", exe, SOURCE, *libs, "-lm")
    if os.path.exists(exe) and not force:
        return Build(exe, cmd, 0.0, True)
    tmp = f"{exe}.{os.getpid()}.tmp"
    t = time.perf_counter()
    proc = subprocess.run([cc, *flags, *cflags, "-o", tmp, SOURCE, *libs, "-lm"], capture_output=True,
                          text=True)
    compile_s = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"compiling the C peer failed ({' '.join(cmd)}):\n{proc.stderr}")
    os.replace(tmp, exe)
    return Build(exe, cmd, compile_s, False)


def fixed_grid_steps(t1: float, dt: float) -> int:
    """Steps of the grid t_k = k h with the last step clipped to t₁ (a step ending within 1e-10
    of t₁ is the last): n = ⌊(t₁ − 1e-10)/h⌋ + 1, as ``smcjax.closedloop.tableau.fixed_grid_steps``."""
    if not (dt > 0 and t1 > 0):
        raise ValueError(f"need t1 > 0 and dt > 0, got t1={t1}, dt={dt}")
    return int(math.floor((t1 - 1e-10) / dt)) + 1


@dataclasses.dataclass
class Result:
    """Per-draw metrics (the names of ``smcjax.closedloop.metrics.Metrics``) and timings."""

    metrics: dict[str, np.ndarray]
    num_steps: np.ndarray
    num_accepted_steps: np.ndarray
    num_rejected_steps: np.ndarray
    status: np.ndarray  # 0 ok, 1 max_steps_reached, 9 nonfinite (indices of smcjax STATUS_NAMES)
    diverged: np.ndarray
    traj_s: np.ndarray  # wall time of each trajectory inside its process
    traj_cpu_s: np.ndarray  # CPU time of each trajectory (its process's; immune to time-slicing)
    wall_s: float  # all processes, from the first start to the last exit
    processes: int
    build: Build


def _gain_vector(controller: str, gains: dict) -> np.ndarray:
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    missing = [g for g in REQUIRED_GAINS[controller] if g not in gains]
    if missing:
        raise ValueError(f"{controller} needs gain(s) {', '.join(missing)}")
    vals = []
    for name in GAIN_ORDER:
        v = np.asarray(gains.get(name, 0.0), dtype=float)
        if v.ndim != 0:
            raise ValueError(f"the C peer takes scalar gains only; {name} has shape {v.shape}")
        vals.append(float(v))
    return np.array(vals)


def _input_file(path, system, controller, gains, actual, nominal, t1, dt, rtol, atol, method,
                max_steps, n_fixed) -> int:
    keys = PARAMS[system]
    nom = {**NOMINAL[system], **(nominal or {})}
    cols = [np.atleast_1d(np.asarray(actual[k], dtype=float)) for k in keys]
    n = len(cols[0])
    if n < 1:
        raise ValueError("need at least one draw")
    if any(len(c) != n for c in cols):
        raise ValueError("all actual parameters need the same number of draws")
    draws = np.zeros((n, 4))
    for j, c in enumerate(cols):
        draws[:, j] = c
    nom_vec = np.zeros(4)
    nom_vec[: len(keys)] = [float(nom[k]) for k in keys]
    head = np.array([_MAGIC, _VERSION, SYSTEMS[system], CONTROLLERS[controller], int(method), n,
                     max_steps, n_fixed], dtype=np.int64)
    par = np.concatenate([[t1, dt, rtol, atol], nom_vec, _gain_vector(controller, gains)])
    with open(path, "wb") as f:
        f.write(head.tobytes())
        f.write(par.astype(np.float64).tobytes())
        f.write(draws.astype(np.float64).tobytes())
    return n


def simulate(system: str, controller: str, gains: dict, actual: dict, *, t1: float,
             dt: float | None = None, rtol: float | None = None, atol: float | None = None,
             nominal: dict | None = None, max_steps: int | None = None,
             processes: int | None = None, initial_step: str | None = None,
             method: str = "dopri5", flags: tuple[str, ...] = DEFAULT_FLAGS) -> Result:
    """Run N closed loops (``actual`` maps each of :data:`PARAMS` [system] to N values).

    Fixed step: ``dt`` without tolerances (Dormand–Prince 5 on t_k = k h).  Adaptive: ``rtol``
    and ``atol`` with ``method`` (:data:`METHODS`; DP5(4) and Rodas5P with diffrax's
    PIDController defaults); ``dt`` is then the initial step.  Without ``dt``, ``initial_step``
    picks it: ``"diffrax"`` (DP5's default) takes 0.01 s (clipped to t₁), which is what
    ``diffeqsolve`` 0.7.2 — hence ``smcjax.simulate(dt=None)`` — uses: its Hairer–Wanner estimate
    applies to a bare ``ODETerm`` only and ``diffeqsolve`` wraps every term in a ``WrapTerm``;
    ``"hairer"`` (Rodas5P's default, as smcjax's adaptive kernel) computes that estimate (as
    ``smcjax.batch.stepping``); CVODE always takes its own first step unless ``dt`` is given.
    The draws are split into ``processes`` contiguous blocks (default ``os.cpu_count()``), each
    run by its own process.
    """
    if system not in SYSTEMS:
        raise ValueError(f"system must be one of {', '.join(SYSTEMS)}, got {system!r}")
    if (rtol is None) != (atol is None):
        raise ValueError("give both rtol and atol (adaptive) or neither (fixed step)")
    adaptive = rtol is not None
    if not adaptive and not (dt and dt > 0):
        raise ValueError("fixed-step runs need dt > 0")
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    n_fixed = 0 if adaptive else fixed_grid_steps(t1, dt)
    if initial_step is None:
        initial_step = "diffrax" if method == "dopri5" else "hairer"
    if initial_step not in INITIAL_STEPS:
        raise ValueError(f"initial_step must be one of {', '.join(INITIAL_STEPS)}, got {initial_step!r}")
    if adaptive and not dt:  # 0: the C program estimates it (CVODE: its own estimate)
        dt = DIFFRAX_FIRST_STEP if initial_step == "diffrax" and method != "cvode-bdf" else 0.0
    b = build(flags=flags, cvode=method == "cvode-bdf")
    procs = max(1, int(processes or os.cpu_count() or 1))
    with tempfile.TemporaryDirectory(prefix="cpeer-") as tmp:
        inp = os.path.join(tmp, "input.bin")
        n = _input_file(inp, system, controller, gains, actual, nominal, float(t1),
                        float(dt or 0.0), float(rtol or 0.0), float(atol or 0.0),
                        METHODS[method] if adaptive else 0,
                        int(max_steps or DEFAULT_MAX_STEPS), n_fixed)
        blocks = [blk for blk in np.array_split(np.arange(n), min(procs, n)) if len(blk)]
        outs = [os.path.join(tmp, f"out{i}.bin") for i in range(len(blocks))]
        t = time.perf_counter()
        running = [subprocess.Popen([b.path, inp, out, str(blk[0]), str(len(blk))],
                                    stderr=subprocess.PIPE) for blk, out in zip(blocks, outs, strict=True)]
        errors = [(p.wait(), p.stderr.read().decode()) for p in running]
        wall = time.perf_counter() - t
        for p in running:
            p.stderr.close()
        bad = [msg for rc, msg in errors if rc != 0]
        if bad:
            raise RuntimeError(f"C peer failed: {bad[0]}")
        rows = np.concatenate([np.fromfile(o, dtype=np.float64).reshape(-1, NOUT) for o in outs])
    return _result(rows, system, wall, len(blocks), b)


def _result(rows, system, wall, procs, b) -> Result:
    metrics = {k: rows[:, s].copy() for k, s in METRIC_COLUMNS.items()}
    p = 2 if system == "spherical-pendulum" else 1
    metrics["final_constraint_residual"] = rows[:, _RESID:_RESID + p].copy()
    status = rows[:, _STATUS].astype(int)
    finite = np.all(np.isfinite(rows[:, :_RESID + p]), axis=1)
    return Result(metrics=metrics, num_steps=rows[:, _STEPS].astype(np.int64),
                  num_accepted_steps=rows[:, _ACCEPTED].astype(np.int64),
                  num_rejected_steps=rows[:, _REJECTED].astype(np.int64), status=status,
                  diverged=(status != 0) | ~finite, traj_s=rows[:, _SECONDS].copy(),
                  traj_cpu_s=rows[:, _CPU_SECONDS].copy(), wall_s=wall,
                  processes=procs, build=b)


__all__ = ["CONTROLLERS", "METRIC_COLUMNS", "NOMINAL", "PAPER_GAINS", "PARAMS", "SYSTEMS", "Build",
           "CompilerMissing", "METHODS", "Result", "available", "build", "compiler", "cvode_available",
           "fixed_grid_steps", "simulate", "sundials_version"]
