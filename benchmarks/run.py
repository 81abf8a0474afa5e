"""Benchmark: smcjax's sweep path against its peers on the paper's spherical-pendulum run.

One command times, side by side in one run, N closed loops of the paper's Sect. 4.1 example
(nominal + actual spherical pendulum, FECM reference force Eq. (8), diagonal continuous SMC
Eqs. (34)-(35) with the paper's gains, Dormand–Prince 5 fixed step h = 1e-4, float64; actual
parameters drawn as ``smcjax sweep spherical-pendulum --draws N --seed 0``):

* ``smcjax``          the sweep path: :class:`smcjax.studies.sweep.ChunkEvaluator` (``jax.jit`` of
                      ``shard_map`` over ``jax.devices()`` of ``simulate_batch(method="fixed-step")``,
                      the kernel of :mod:`smcjax.batch.fixed_step`), one host device;
* ``smcjax-nolower``  the same with ``lower_linalg=False`` (XLA's batched LAPACK/dot calls);
* ``smcjax-2dev``     the sweep's sharded computation on 2 host devices (a subprocess started
                      with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``; the draws are
                      sharded over both cores): ``jax.jit(shard_map(simulate_batch))`` without
                      ChunkEvaluator's mass-bound post-processing, whose batched LAPACK SVD
                      deadlocks with 2 host devices on 2 cores (``--path-2dev sweep`` times the
                      full ChunkEvaluator; see ``_run_2dev``);
* ``diffrax-vmap``    the straightforward peer: ``jax.jit(jax.vmap(diffrax.diffeqsolve))`` of the
                      closed-loop vector field (smcjax's ``closed_loop_signals``), ``Dopri5`` with
                      ``ConstantStepSize``, ∫e, ΔE, ∫e² in the state and |e| saved at every step
                      (``SaveAt(steps=True)``) for max|e|;
* ``numba``           a compiled single-core peer (``benchmarks/numba_peer.py``: the same closed
                      loop hand-written with scalars, draws in a serial loop);
* ``scipy``           ``scipy.integrate.solve_ivp(RK45)`` forced to the fixed step
                      (``first_step = max_step = h``, tolerances so loose that no step is
                      rejected) on the plain-NumPy right-hand side of ``tests/reference_numpy.py``,
                      in a Python loop over draws.

Compile time is measured separately (``lower().compile()``; numba: the first call); run times
are medians of ``--repeats`` calls.  Large N at the full 10 s horizon is expensive on 2 cores, so
each N runs to ``t1_N = min(--t1, --traj-seconds / N)`` and the table reports the cost per
trajectory *per simulated second* and its ×10 extrapolation ("ms / 10-s traj", starred where
t1_N < 10 s).  The integration is a fixed number of identical steps, so its cost is linear in
t1 (compile time is excluded).  Serial peers (numba, scipy) are timed on a subset of the draws
(their cost per trajectory does not depend on N); the table says how many.

Every peer's metrics are checked against smcjax's on the same draws and horizon: the table
prints the largest relative difference max|a − b| / max|b| of max_t|e_i| and ΔE_i (Eq. (58)).

    python benchmarks/run.py                       # N = 1 64 1024 4096 16384 (~15 min)
    python benchmarks/run.py --quick               # N = 1 64 1024, short horizons (~5 min)
    python benchmarks/run.py --sizes 1 64 1024 4096 --repeats 3 --json benchmarks/results.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

PEERS = ("smcjax", "smcjax-nolower", "smcjax-2dev", "diffrax-vmap", "numba", "scipy")
OPTIONAL_PEERS = ("diffrax-vmap-lower",)  # diffrax-vmap with lower_small_linalg on its RHS
COMPARED = ("max_abs_error", "control_cost", "integral_squared_error", "final_abs_error")
SYSTEM = "spherical-pendulum"
CONTROLLER = "diag-smc"


def force_host_devices(n: int) -> None:
    """Set ``--xla_force_host_platform_device_count=n`` (must run before jax is imported)."""
    if "jax" in sys.modules:
        raise RuntimeError("force_host_devices must be called before jax is imported")
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", os.environ.get("XLA_FLAGS", ""))
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")


def horizon(n_draws: int, t1: float, traj_seconds: float, dt: float) -> float:
    """t1_N = min(t1, traj_seconds / N), rounded to 3 significant digits, at least 100 steps."""
    t = min(t1, traj_seconds / n_draws)
    if t < t1:
        t = float(f"{t:.3g}")
    return max(t, 100 * dt)


# ---------------------------------------------------------------------------------------------
# the JAX side (imported lazily: the 2-device worker sets XLA_FLAGS first)


def _setup():
    import jax

    jax.config.update("jax_enable_x64", True)
    from smcjax.control.controllers import make_controller
    from smcjax.systems import get_example

    ex = get_example(SYSTEM)
    gains = dict(ex.gains[CONTROLLER])
    return ex, gains, make_controller(CONTROLLER, gains)


def draws(n: int, seed: int = 0) -> dict:
    """The actual parameters of ``smcjax sweep spherical-pendulum --draws n --seed seed``."""
    import numpy as np

    from smcjax.studies.tune import sample_draws

    return {k: np.asarray(v) for k, v in sample_draws(SYSTEM, n, seed).items()}


def _block(x):
    import jax

    return jax.block_until_ready(x)


def measure_smcjax(n: int, t1: float, dt: float, repeats: int, *, lower_linalg: bool = True,
                   chunk: int | None = None, progress=None) -> dict:
    """The sweep path (ChunkEvaluator over all jax.devices()); returns timings and metrics."""
    import diffrax
    import jax
    import numpy as np

    from smcjax.studies.sweep import ChunkEvaluator

    ex, gains, ctrl = _setup()
    p = draws(n)
    chunk = n if chunk is None else min(int(chunk), n)
    sim = dict(t1=t1, dt=dt, solver=diffrax.Dopri5(), lower_linalg=lower_linalg)
    ev = ChunkEvaluator(ex, ctrl, sim, chunk, ex.actual_keys, method="fixed-step")
    runs, out = [], None
    for r in range(repeats):
        t = time.perf_counter()
        parts = [ev({k: v[s:s + chunk] for k, v in p.items()}) for s in range(0, n, chunk)]
        wall = time.perf_counter() - t
        if r == 0:
            wall -= ev.compile_s
        runs.append(wall)
        out = parts
        if progress is not None:
            progress(f"repeat {r + 1}/{repeats}: {wall:.3f} s (compile {ev.compile_s:.1f} s)")
    metrics = {k: np.concatenate([o[k] for o in out]).tolist() for k in COMPARED}
    return dict(compile_s=ev.compile_s, runs_s=runs, draws_timed=n, devices=len(jax.devices()),
                lanes=ev.size * math.ceil(n / chunk), metrics=metrics)


def measure_shard_map(n: int, t1: float, dt: float, repeats: int, *, lower_linalg: bool = True,
                      progress=None) -> dict:
    """The sweep's sharded computation without its post-processing: ``jax.jit(shard_map(
    simulate_batch(method="fixed-step")))`` over ``jax.devices()``, each device's share padded to
    a multiple of :data:`smcjax.studies.sweep.LANES` draws, as in :class:`smcjax.studies.sweep.ChunkEvaluator`.

    ChunkEvaluator also computes ‖M_a‖₂ per draw with a batched LAPACK SVD; with 2 host devices
    on 2 cores that call deadlocks (see ``_run_2dev``), so the 2-device rows use this function.
    """
    import diffrax
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from smcjax.batch import example_builder, simulate_batch
    from smcjax.studies.sweep import LANES

    ex, gains, ctrl = _setup()
    build = example_builder(ex)
    devices = jax.devices()
    size = math.ceil(n / len(devices) / LANES) * LANES * len(devices)
    mesh = Mesh(np.array(devices), ("draws",))
    spec = PartitionSpec("draws")

    def local(p):
        res = simulate_batch(build, p, ctrl, method="fixed-step", t1=t1, dt=dt,
                             solver=diffrax.Dopri5(), lower_linalg=lower_linalg)
        return {k: getattr(res.metrics, k) for k in COMPARED}

    fn = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))
    p = draws(n)
    arrays = {k: jax.device_put(np.concatenate([v, np.repeat(v[-1:], size - n)]),
                                NamedSharding(mesh, spec)) for k, v in p.items()}
    t = time.perf_counter()
    compiled = fn.lower(arrays).compile()
    compile_s = time.perf_counter() - t
    runs, out = [], None
    for r in range(repeats):
        t = time.perf_counter()
        out = {k: np.asarray(v)[:n] for k, v in compiled(arrays).items()}
        runs.append(time.perf_counter() - t)
        if progress is not None:
            progress(f"repeat {r + 1}/{repeats}: {runs[-1]:.3f} s (compile {compile_s:.1f} s)")
    return dict(compile_s=compile_s, runs_s=runs, draws_timed=n, devices=len(devices),
                lanes=size, metrics={k: out[k].tolist() for k in COMPARED})


def _diffrax_peer(t1: float, dt: float, lower: bool = False):
    """``jax.jit(jax.vmap(solve))``: the straightforward diffrax batch (see the module docstring)."""
    import diffrax
    import jax
    import jax.numpy as jnp

    from smcjax.batch import example_builder
    from smcjax.batch._lowering import lower_small_linalg
    from smcjax.batch.fixed_step import fixed_grid_steps
    from smcjax.closedloop.signals import ClosedLoopState, closed_loop_signals, initial_state

    ex, gains, ctrl = _setup()
    build = example_builder(ex)
    n_steps = fixed_grid_steps(0.0, t1, dt)

    def vf(t, y, problem):
        sig = closed_loop_signals(problem, ctrl, t, y)
        return ClosedLoopState(q=y.qd, qd=sig.qdd, qc=y.qcd, qcd=sig.qcdd, e_int=sig.e,
                               ctrl=sig.ctrl_dot, control_cost=jnp.abs(sig.u), ise=sig.e**2,
                               monitors=None)

    field = lower_small_linalg(vf) if lower else vf

    def abs_e(t, y, problem):
        return jnp.abs(y.qc - y.q)

    def one(p):
        problem = build(p)
        y0 = initial_state(problem, ctrl)
        y0 = ClosedLoopState(*(getattr(y0, f) for f in ("q", "qd", "qc", "qcd", "e_int", "ctrl",
                                                         "control_cost", "ise")), monitors=None)
        saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(t1=True),
                                      diffrax.SubSaveAt(t0=True, steps=True, fn=abs_e)])
        sol = diffrax.diffeqsolve(diffrax.ODETerm(field), diffrax.Dopri5(), problem.t0, t1, dt, y0,
                                  problem, saveat=saveat,
                                  stepsize_controller=diffrax.ConstantStepSize(),
                                  max_steps=n_steps, throw=False)
        final, es = sol.ys
        final = jax.tree_util.tree_map(lambda x: x[-1], final)
        max_e = jnp.max(jnp.where(jnp.isfinite(es), es, -jnp.inf), axis=0)
        return {"max_abs_error": max_e, "control_cost": final.control_cost,
                "integral_squared_error": final.ise, "final_abs_error": jnp.abs(final.qc - final.q),
                "num_steps": sol.stats["num_steps"]}

    return jax.jit(jax.vmap(one)), n_steps


def measure_diffrax(n: int, t1: float, dt: float, repeats: int, lower: bool = False) -> dict:
    import jax.numpy as jnp
    import numpy as np

    fn, n_steps = _diffrax_peer(t1, dt, lower)
    p = {k: jnp.asarray(v) for k, v in draws(n).items()}
    t = time.perf_counter()
    compiled = fn.lower(p).compile()
    compile_s = time.perf_counter() - t
    runs, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = _block(compiled(p))
        runs.append(time.perf_counter() - t)
    if not np.all(np.asarray(out["num_steps"]) == n_steps):
        raise RuntimeError(f"diffrax-vmap took {np.asarray(out['num_steps'])} steps, expected {n_steps}")
    metrics = {k: np.asarray(out[k]).tolist() for k in COMPARED}
    return dict(compile_s=compile_s, runs_s=runs, draws_timed=n, metrics=metrics)


_NUMBA_COMPILED: list = []


def measure_numba(k: int, t1: float, dt: float, repeats: int) -> dict:
    import numpy as np

    sys.path.insert(0, HERE)
    import numba_peer

    from smcjax.batch.fixed_step import fixed_grid_steps
    from smcjax.systems import get_example

    ex = get_example(SYSTEM)
    gains = ex.gains[CONTROLLER]
    p = draws(k)
    n_steps = fixed_grid_steps(0.0, t1, dt)
    compile_s = None  # reported once: the first call in the process compiles
    if not _NUMBA_COMPILED:
        t = time.perf_counter()
        numba_peer.simulate_many(ex.nominal_params, {q: v[:1] for q, v in p.items()}, gains, t1, dt, 1)
        compile_s = time.perf_counter() - t
        _NUMBA_COMPILED.append(True)
    runs, rows = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        rows = numba_peer.simulate_many(ex.nominal_params, p, gains, t1, dt, n_steps)
        runs.append(time.perf_counter() - t)
    m = numba_peer.metrics_dict(rows)
    return dict(compile_s=compile_s, runs_s=runs, draws_timed=k,
                metrics={q: np.asarray(m[q]).tolist() for q in COMPARED})


def scipy_one(nom: tuple, act: tuple, gains: dict, t1: float, dt: float):
    """solve_ivp(RK45) at the fixed step h on the plain-NumPy RHS; returns the compared metrics."""
    import numpy as np
    from scipy.integrate import solve_ivp

    sys.path.insert(0, ROOT)
    from tests.reference_numpy import L, rhs

    q0 = np.array([L / np.sqrt(2), L / 2, -L / 2])
    qd0 = np.array([-np.sqrt(2), 2.0, 0.0])
    y0 = np.concatenate([q0, qd0, q0, qd0, np.zeros(9)])
    # first_step = max_step = h and tolerances no step can violate: every step is accepted
    sol = solve_ivp(lambda t, y: rhs(y, nom, act, CONTROLLER, gains), (0.0, t1), y0, method="RK45",
                    first_step=dt, max_step=dt, rtol=1e6, atol=1e6)
    if sol.status != 0:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    y = sol.y
    e = np.abs(y[6:9] - y[0:3])
    return {"max_abs_error": e.max(axis=1), "control_cost": y[15:18, -1],
            "integral_squared_error": y[18:21, -1], "final_abs_error": e[:, -1],
            "num_steps": len(sol.t) - 1}


def measure_scipy(k: int, t1: float, dt: float, repeats: int) -> dict:
    import numpy as np

    from smcjax.systems import get_example

    ex = get_example(SYSTEM)
    gains = dict(ex.gains[CONTROLLER])
    p = draws(k)
    nom = tuple(ex.nominal_params[q] for q in ("m", "g", "cd"))
    runs, res = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        res = [scipy_one(nom, tuple(float(p[q][i]) for q in ("m", "g", "cd")), gains, t1, dt)
               for i in range(k)]
        runs.append(time.perf_counter() - t)
    metrics = {q: np.stack([r[q] for r in res]).tolist() for q in COMPARED}
    return dict(compile_s=None, runs_s=runs, draws_timed=k, metrics=metrics,
                num_steps=[r["num_steps"] for r in res])


def smcjax_reference(k: int, t1: float, dt: float) -> dict:
    """Metrics of simulate_batch(method="fixed-step") for the first k draws (untimed)."""
    import numpy as np

    from smcjax.batch import example_builder, simulate_batch

    ex, gains, ctrl = _setup()
    r = simulate_batch(example_builder(ex), draws(k), ctrl, method="fixed-step", t1=t1, dt=dt)
    return {q: np.asarray(getattr(r.metrics, q)).tolist() for q in COMPARED}


# ---------------------------------------------------------------------------------------------
# comparison, table, driver


def rel_diff(a, b) -> float:
    """max |a − b| / max |b| over the draws and components (the scale-relative difference)."""
    import numpy as np

    a, b = np.asarray(a, float), np.asarray(b, float)
    b = b[: len(a)]
    return float(np.max(np.abs(a - b)) / (np.max(np.abs(b)) + 1e-300))


def _fmt(x, spec):
    return "—" if x is None else format(x, spec)


def make_table(rows: list[dict]) -> str:
    head = ("N", "peer", "t1 s", "draws", "compile s", "run s", "ms/traj", "ms/10s-traj",
            "x smcjax", "dmax|e|", "dDeltaE")
    lines = []
    for r in rows:
        lines.append((
            str(r["N"]), r["peer"], f"{r['t1']:g}", str(r["draws_timed"]),
            _fmt(r["compile_s"], ".2f"), f"{r['run_s']:.3f}", f"{r['ms_per_traj']:.3g}",
            f"{r['ms_per_10s_traj']:.3g}" + ("*" if r["t1"] < 10 else ""),
            _fmt(r.get("ratio"), ".2f"), _fmt(r.get("rel_diff_max_abs_error"), ".1e"),
            _fmt(r.get("rel_diff_control_cost"), ".1e"),
        ))
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:>{w}}}" if i != 1 else f"{{:<{w}}}" for i, w in enumerate(widths))
    out = [fmt.format(*head), fmt.format(*("-" * w for w in widths))]
    out += [fmt.format(*line) for line in lines]
    return "\n".join(out)


def _row(peer, N, t1, res, ref_metrics=None):
    run = statistics.median(res["runs_s"])
    k = res["draws_timed"]
    row = dict(peer=peer, N=N, t1=t1, draws_timed=k, compile_s=res.get("compile_s"),
               run_s=run, runs_s=res["runs_s"], ms_per_traj=1e3 * run / k,
               ms_per_traj_per_sim_s=1e3 * run / k / t1)
    row["ms_per_10s_traj"] = 10.0 * row["ms_per_traj_per_sim_s"]
    for key in ("devices", "lanes", "num_steps", "note"):
        if key in res:
            row[key] = res[key]
    if ref_metrics is not None:
        for q in COMPARED:
            row[f"rel_diff_{q}"] = rel_diff(res["metrics"][q], ref_metrics[q])
    return row


def _run_2dev(n, t1, dt, repeats, chunk, stall_s: float, path: str, tries: int = 2) -> dict:
    """Measure smcjax on 2 host devices in a subprocess (XLA_FLAGS must precede jax's import).

    ``path="shard_map"`` (default) times :func:`measure_shard_map`; ``path="sweep"`` the full
    :class:`smcjax.studies.sweep.ChunkEvaluator`, which (before commit c48bf5e moved ‖M_a‖₂ to the host)
    deadlocked on this 2-core machine from N ≈ 1024:
    both devices' programs sit in jax's batched LAPACK SVD kernel (``lapack_dgesdd_ffi`` →
    ``jax::ParallelBatchMap`` → ``BlockingCounter::Wait``, from ``jnp.linalg.norm(M, 2)`` in
    ``sweep._mass_bounds``), waiting for intra-op pool threads that the two device executions
    themselves occupy (gdb stacks; 4 of 4 runs at N = 1024 hung on the 1st or 2nd call,
    ``--xla_cpu_multi_thread_eigen=false`` did not help).  The worker prints a line after
    compiling and after every timed call; if it prints nothing for ``stall_s`` seconds it is
    killed and started again (once); a row that still fails is reported as NOT MEASURED.
    """
    import tempfile
    import threading

    attempts = []
    for attempt in range(tries):
        with tempfile.TemporaryDirectory() as d:
            spec, out = os.path.join(d, "spec.json"), os.path.join(d, "out.json")
            with open(spec, "w") as f:
                json.dump(dict(n=n, t1=t1, dt=dt, repeats=repeats, chunk=chunk, path=path), f)
            proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--worker-2dev",
                                     spec, out], cwd=ROOT, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True)
            last = [time.monotonic()]

            def pump(proc=proc, last=last):
                for line in proc.stdout:
                    last[0] = time.monotonic()
                    print(f"    [2dev] {line.rstrip()}", flush=True)

            th = threading.Thread(target=pump, daemon=True)
            th.start()
            while proc.poll() is None:
                time.sleep(1.0)
                if time.monotonic() - last[0] > stall_s:
                    proc.kill()
                    proc.wait()
                    break
            th.join(timeout=5)
            if proc.returncode == 0 and os.path.exists(out):
                with open(out) as f:
                    res = json.load(f)
                if attempts:
                    res["note"] = (f"2-device worker: {'; '.join(attempts)}; "
                                   f"attempt {attempt + 1} succeeded")
                return res
            why = (f"attempt {attempt + 1} stalled (no output for {stall_s:g} s), killed"
                   if proc.returncode in (-9, 137) else
                   f"attempt {attempt + 1} failed with exit code {proc.returncode}")
            attempts.append(why)
            print(f"    [2dev] {why}", flush=True)
    return {"error": "; ".join(attempts)}


def worker_2dev(spec_path: str, out_path: str) -> int:
    force_host_devices(2)
    print("worker started", flush=True)
    import jax

    with open(spec_path) as f:
        spec = json.load(f)
    if len(jax.devices()) != 2:
        raise RuntimeError(f"expected 2 host devices, got {jax.devices()}")
    print(f"{len(jax.devices())} devices; N={spec['n']} t1={spec['t1']:g}", flush=True)
    measure = measure_smcjax if spec["path"] == "sweep" else measure_shard_map
    kw = dict(chunk=spec["chunk"]) if spec["path"] == "sweep" else {}
    res = measure(spec["n"], spec["t1"], spec["dt"], spec["repeats"],
                  progress=lambda msg: print(msg, flush=True), **kw)
    with open(out_path, "w") as f:
        json.dump(res, f)
    return 0


def machine_info() -> dict:
    import jax

    info = dict(python=platform.python_version(), platform=platform.platform(),
                cpu_count=os.cpu_count(), jax=jax.__version__, backend=jax.default_backend())
    try:
        with open("/proc/cpuinfo") as f:
            models = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        info["cpu"] = models[0] if models else None
    except OSError:
        info["cpu"] = None
    for mod in ("diffrax", "equinox", "numba", "scipy", "numpy"):
        try:
            info[mod] = __import__(mod).__version__
        except ImportError:
            info[mod] = None
    return info


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=None,
                   help="numbers of draws N (default 1 64 1024 4096 16384; --quick: 1 64 1024)")
    p.add_argument("--t1", type=float, default=10.0, help="full horizon in s (default 10)")
    p.add_argument("--dt", type=float, default=1e-4, help="fixed step (default 1e-4, the paper's)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per cell (default 3; quick 2)")
    p.add_argument("--traj-seconds", type=float, default=None,
                   help="simulated trajectory-seconds per timed call: t1_N = min(t1, this/N) "
                        "(default 320; quick 128)")
    p.add_argument("--peers", nargs="+", default=list(PEERS), choices=PEERS + OPTIONAL_PEERS,
                   help=f"default: {' '.join(PEERS)}")
    p.add_argument("--diffrax-max-n", type=int, default=4096,
                   help="largest N timed for diffrax-vmap peers (default 4096)")
    p.add_argument("--nolower-max-n", type=int, default=4096,
                   help="largest N timed for smcjax-nolower (default 4096: at N = 16384 its batched "
                        "LAPACK eigh deadlocked here, lapack_dsyevd_ffi -> ParallelBatchMap)")
    p.add_argument("--numba-traj-seconds", type=float, default=None,
                   help="trajectory-seconds timed for numba per N (default 160; quick 64)")
    p.add_argument("--scipy-draws", type=int, default=2, help="draws timed for scipy (default 2)")
    p.add_argument("--scipy-t1", type=float, default=None, help="scipy horizon (default 0.2; quick 0.05)")
    p.add_argument("--scipy-max-n", type=int, default=64,
                   help="show the scipy row for N up to this (default 64)")
    p.add_argument("--chunk", type=int, default=None,
                   help="draws per compiled call for the smcjax rows (default: all N at once)")
    p.add_argument("--path-2dev", choices=("shard_map", "sweep"), default="shard_map",
                   help="2-device rows: the sweep's shard_map of simulate_batch (default) or the "
                        "full ChunkEvaluator (deadlocks here from N ~ 1024, see _run_2dev)")
    p.add_argument("--stall-timeout", type=float, default=150.0,
                   help="kill and restart the 2-device worker after this many silent seconds")
    p.add_argument("--quick", action="store_true", help="small sizes and short horizons (~5 min)")
    p.add_argument("--json", default=None, help="write the results here (default: print only)")
    p.add_argument("--worker-2dev", nargs=2, metavar=("SPEC", "OUT"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    q = a.quick
    a.sizes = a.sizes or ([1, 64, 1024] if q else [1, 64, 1024, 4096, 16384])
    a.repeats = a.repeats or (2 if q else 3)
    a.traj_seconds = a.traj_seconds or (128.0 if q else 320.0)
    a.numba_traj_seconds = a.numba_traj_seconds or (64.0 if q else 160.0)
    a.scipy_t1 = a.scipy_t1 or (0.05 if q else 0.2)
    for name in ("repeats", "scipy_draws"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if any(n < 1 for n in a.sizes):
        p.error("--sizes must be >= 1")
    if not (a.t1 > 0 and a.dt > 0 and a.traj_seconds > 0):
        p.error("--t1, --dt and --traj-seconds must be > 0")
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.worker_2dev:
        return worker_2dev(*a.worker_2dev)
    force_host_devices(1)
    import jax

    jax.config.update("jax_enable_x64", True)
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    sizes = sorted(set(a.sizes))
    cells = {n: horizon(n, a.t1, a.traj_seconds, a.dt) for n in sizes}
    print(f"smcjax benchmark: {SYSTEM}, {CONTROLLER} (paper gains), Dopri5 h={a.dt:g}, float64; "
          f"N={sizes}, repeats={a.repeats}, t1_N = min({a.t1:g}, {a.traj_seconds:g}/N)", flush=True)
    rows, errors = [], []
    scipy_res = None
    for n in sizes:
        t1 = cells[n]
        ref = None
        if "smcjax" in a.peers:
            res = measure_smcjax(n, t1, a.dt, a.repeats, chunk=a.chunk)
            ref = res["metrics"]
            rows.append(_row("smcjax", n, t1, res))
            rows[-1]["ratio"] = 1.0
            print(f"  N={n} t1={t1:g} smcjax: {rows[-1]['ms_per_traj']:.3g} ms/traj", flush=True)
        if "smcjax-nolower" in a.peers and n <= a.nolower_max_n:
            rows.append(_row("smcjax-nolower", n, t1,
                             measure_smcjax(n, t1, a.dt, a.repeats, lower_linalg=False,
                                            chunk=a.chunk), ref))
        if "smcjax-2dev" in a.peers:
            print(f"  N={n} smcjax-2dev (subprocess, 2 host devices) ...", flush=True)
            res = _run_2dev(n, t1, a.dt, a.repeats, a.chunk, a.stall_timeout, a.path_2dev)
            if "error" in res:
                errors.append(f"smcjax-2dev N={n}: {res['error']}")
            else:
                rows.append(_row("smcjax-2dev", n, t1, res, ref))
        for peer, lower in (("diffrax-vmap", False), ("diffrax-vmap-lower", True)):
            if peer in a.peers and n <= a.diffrax_max_n:
                rows.append(_row(peer, n, t1, measure_diffrax(n, t1, a.dt, a.repeats, lower), ref))
                print(f"  N={n} {peer}: {rows[-1]['ms_per_traj']:.3g} ms/traj", flush=True)
        if "numba" in a.peers:
            k = int(min(n, max(1, a.numba_traj_seconds // t1)))
            res = measure_numba(k, t1, a.dt, a.repeats)
            if k < n:
                res["note"] = f"timed on {k} of {n} draws (serial loop: cost per draw is independent of N)"
            rows.append(_row("numba", n, t1, res, ref))
        if a.json:  # partial results after every N (a later hang loses nothing measured)
            with open(a.json + ".partial", "w") as f:
                json.dump(rows, f, indent=1)
        if "scipy" in a.peers and n <= a.scipy_max_n:
            if scipy_res is None:
                k = a.scipy_draws
                print(f"  scipy: {k} draw(s) x {a.scipy_t1:g} s ...", flush=True)
                scipy_res = measure_scipy(k, a.scipy_t1, a.dt, a.repeats)
                scipy_ref = smcjax_reference(k, a.scipy_t1, a.dt)
                scipy_res["note"] = (f"one measurement ({k} draws, t1={a.scipy_t1:g} s) shown for "
                                     "every N <= scipy-max-n (serial loop)")
            rows.append(_row("scipy", n, a.scipy_t1, scipy_res, scipy_ref))
    base = {r["N"]: r for r in rows if r["peer"] == "smcjax"}
    for r in rows:
        b = base.get(r["N"])
        if b is not None and r["peer"] != "smcjax":
            r["ratio"] = r["ms_per_traj_per_sim_s"] / b["ms_per_traj_per_sim_s"]
    table = make_table(rows)
    wall = time.perf_counter() - t_start
    load1 = os.getloadavg()
    notes = [
        "ms/traj: median wall time of one timed call / draws timed, at that row's t1.",
        "ms/10s-traj: cost per trajectory per simulated second x 10 (* = extrapolated from t1 < 10 s;"
        " the fixed-step cost is linear in t1, compile excluded).",
        "x smcjax: ms per trajectory per simulated second / that of smcjax (1 device) at the same N"
        " (> 1: smcjax is faster).",
        "dmax|e|, dDeltaE: max |peer - smcjax| / max |smcjax| over the timed draws of max_t|e_i|"
        " and Delta E_i = int |u_i| dt (Eq. (58)).",
    ]
    notes += [f"{r['peer']} N={r['N']}: {r['note']}" for r in rows if "note" in r and
              (r["peer"] != "scipy" or r["N"] == min(x["N"] for x in rows if x["peer"] == "scipy"))]
    if "smcjax-2dev" in a.peers:
        notes.append("smcjax-2dev: " + ("jax.jit(shard_map(simulate_batch(method='fixed-step'))) "
                     "over 2 host devices (the sweep's sharded computation without its mass-bound "
                     "post-processing, whose batched LAPACK SVD deadlocks with 2 devices here)"
                     if a.path_2dev == "shard_map" else "smcjax.studies.sweep.ChunkEvaluator on 2 host devices"))
    notes += [f"NOT MEASURED: {e}" for e in errors]
    notes.append(f"load average before/after: {load0[0]:.2f} / {load1[0]:.2f} "
                 f"(shared machine: timings are noisy); total wall {wall:.0f} s")
    print()
    print(table)
    print()
    print("\n".join(notes))
    if a.json:
        result = dict(
            command=" ".join([os.path.relpath(sys.argv[0], ROOT) if sys.argv else "run.py",
                              *(argv if argv is not None else sys.argv[1:])]),
            settings=dict(system=SYSTEM, controller=CONTROLLER, dt=a.dt, t1=a.t1,
                          sizes=sizes, horizons={str(n): cells[n] for n in sizes},
                          repeats=a.repeats, traj_seconds=a.traj_seconds, peers=a.peers,
                          chunk=a.chunk, scipy_t1=a.scipy_t1, scipy_draws=a.scipy_draws),
            machine=machine_info(), load_average=[load0, load1], wall_s=wall,
            rows=rows, table=table, notes=notes, errors=errors,
        )
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
