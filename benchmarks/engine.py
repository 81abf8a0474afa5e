"""Benchmark of issue 11: smcjax's batch engines side by side with diffrax, numba and a C peer.

Rows (the closed loops of the paper, actual parameters as ``smcjax sweep SYSTEM --draws N
--seed 0``; float64):

=============  ============================================================================
``W1-fixed``     spherical pendulum (Sect. 4.1), diag-smc with the paper's gains (Γ = 2;
                 ``--w1-gamma 20`` for the paper's second set), Dormand–Prince 5, h = 1e-4
``W1-adaptive``  the same loop, per-draw adaptive steps at the contract tolerance
``W2``           triple pendulum (Sect. 4.2), matrix-smc, paper gains Γ = 40, λ_M = 30, adaptive
``W3``           the same with Γ = 400, λ_M = 50, adaptive
``W2-fixed``     (optional) W2 with fixed DP5 steps, h = 1e-5
``W3-fixed``     (optional) W3 with fixed DP5 steps, h = 1e-6 (h = 1e-5 is beyond DP5's
                 stability limit for Γ = 400)
=============  ============================================================================

The contract tolerance is ``smcjax.batch.adaptive.DEFAULT_RTOL/DEFAULT_ATOL`` when that module
defines them (else rtol = 1e-6, atol = 1e-9).  Engines:

* ``smcjax-fixed``     ``simulate_batch(method="fixed-step", backend="xla")`` (fixed rows: XLA's loop);
* ``smcjax-fixed-c``   the same with ``backend="c"``: the scalarised step as generated C (the
                       sweep's default loop where a C compiler exists);
* ``smcjax-auto``      ``simulate_batch(method="adaptive", adaptive_method=M)`` with M the method
                       :func:`smcjax.batch.adaptive.choose_method` picks for the row's first draw
                       (Rodas5P for the paper's SMC loops; the choice and its reason are recorded);
* ``smcjax-dp5``       ``simulate_batch(method="adaptive", adaptive_method="dopri5")``: the
                       explicit pair with per-draw steps (the C peer's stepping);
* ``smcjax-auto-c``, ``smcjax-dp5-c``: the same with ``backend="c"``: every draw's attempts as
                       one generated C loop (a sweep's default for the explicit pairs);
* ``diffrax``          ``simulate_batch(method="diffrax")``: ``jax.vmap`` of ``smcjax.simulate``
                       (``ConstantStepSize`` or ``PIDController``);
* ``numba``            ``benchmarks/numba_peer.py`` (W1-fixed only; one core, serial loop);
* ``cpeer``            ``benchmarks/c_peer``: the same closed loop in plain scalar C (``cc -O2``),
                       one process per core (``--processes``, default all cores); adaptive rows
                       with explicit DP5(4) (diffrax's controller).  Its cost per draw does not
                       depend on N, so ``--cpeer-draws ROW=K`` times only the first K draws
                       (defaults: W2 64, W3 16 — a W3 trajectory costs ~7 s of C); the run is
                       made once per row and reused for every N ≥ K;
* ``crodas5p``         (adaptive rows) the C program with Rodas5P: smcjax's tableau and step
                       controller, a forward-difference Jacobian once per accepted step, dense
                       LU — the stiff peer of ``smcjax-auto``;
* ``cvode``            (adaptive rows) the C program with SUNDIALS CVODES' variable-order BDF
                       (dense Newton, its own difference-quotient Jacobian), linked against the
                       system's SUNDIALS (Debian ``libsundials-dev``; ``$SUNDIALS_DIR``).

``--rtols R1 R2 ...`` measures every adaptive row at each relative tolerance (atol scaled
with it, the contract's atol/rtol ratio), so that engines can be compared *at equal accuracy*:
the notes interpolate each C peer's cost (log–log, between its measured tolerances) at the
``dev fine`` an smcjax engine reached, and say whether the targets of issue 24 are met.
``--whole-process`` times ``smcjax sweep`` for each row at the largest N (the middle of
``--rtols``) as a user runs it (a fresh process, empty compile cache; wall and CPU seconds),
and ``--readme README.md`` rewrites the performance table between the README's
``engine-table`` markers from this run.

The JAX engines run in a fresh worker process each (``XLA_FLAGS`` with ``--devices`` host
devices, default all cores; the draws are sharded over them with ``shard_map``, each device's
share padded to a multiple of 8 lanes as the sweep does), watched by ``--timeout``.  Compile
time (``lower().compile()``; numba: its first call; C: ``cc``) is reported apart from run time;
run times are medians of ``--repeats`` calls.  ``x C`` is the engine's wall time per trajectory
over the C peer's at the same row and N (> 1: slower than C).

Every row's metrics are checked: ``dev C`` is the largest scale-relative difference
max|a − b| / max|b| (over draws and coordinates) of the eight per-run metrics against the C
peer with the same stepping; ``dev fine`` that of the contract metrics (max|e|, max|ė|, ΔE,
max|u|, max‖δq̈‖∞) on the first ``--fine-draws`` draws against a converged fixed-step reference
(the C peer at ``--fine-dt``; the smcjax fixed-step kernel where there is no C compiler).

    python benchmarks/engine.py                                   # full: 4 rows x N = 64 1024 4096, t1 = 10 s
    python benchmarks/engine.py --rows W1-fixed W1-adaptive --sizes 64 --t1 1 --json /tmp/e.json
    python benchmarks/engine.py --rows W2 --engines cpeer smcjax-auto --sizes 1024

Whole-process figures (compile, tracing, I/O included) are measured outside this script, e.g.
``/usr/bin/time -v smcjax sweep spherical-pendulum --draws 1024 --seed 0 --out /tmp/w1 --no-progress``
(see benchmarks/README.md).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import c_peer  # noqa: E402  (benchmarks/c_peer: no jax, no smcjax)

LANES = 8  # each device's share of the draws is padded to a multiple of this (as the sweep)
FALLBACK_RTOL, FALLBACK_ATOL = 1e-6, 1e-9

ROWS = {
    "W1-fixed": dict(system="spherical-pendulum", controller="diag-smc", gains="W1", dt=1e-4,
                     adaptive=False, fine_dt=2.5e-5),
    "W1-adaptive": dict(system="spherical-pendulum", controller="diag-smc", gains="W1", dt=None,
                        adaptive=True, fine_dt=2.5e-5),
    "W2": dict(system="triple-pendulum", controller="matrix-smc", gains="W2", dt=None,
               adaptive=True, fine_dt=2.5e-6),
    "W3": dict(system="triple-pendulum", controller="matrix-smc", gains="W3", dt=None,
               adaptive=True, fine_dt=5e-7),
    "W2-fixed": dict(system="triple-pendulum", controller="matrix-smc", gains="W2", dt=1e-5,
                     adaptive=False, fine_dt=2.5e-6),
    "W3-fixed": dict(system="triple-pendulum", controller="matrix-smc", gains="W3", dt=1e-6,
                     adaptive=False, fine_dt=5e-7),
}
DEFAULT_ROWS = ("W1-fixed", "W1-adaptive", "W2", "W3")
ENGINES = ("smcjax-fixed", "smcjax-fixed-c", "smcjax-auto", "smcjax-auto-c", "smcjax-dp5", "smcjax-dp5-c", "diffrax",
           "numba", "cpeer", "crodas5p",
           "cvode")
#: the C program's engines -> its integrator (c_peer.METHODS; fixed rows: the DP5 grid)
C_ENGINES = {"cpeer": "dopri5", "crodas5p": "rodas5p", "cvode": "cvode-bdf"}
C_LABELS = {"cpeer": "C DP5", "crodas5p": "C Rodas5P", "cvode": "CVODE BDF"}
JAX_ENGINES = ("smcjax-fixed", "smcjax-fixed-c", "smcjax-auto", "smcjax-auto-c", "smcjax-dp5", "smcjax-dp5-c",
               "diffrax")
ADAPTIVE_ENGINES = ("smcjax-auto", "smcjax-auto-c", "smcjax-dp5", "smcjax-dp5-c")
#: draws the C peer times per row by default (its cost per draw does not depend on N)
CPEER_DRAWS = {"W2": 64, "W3": 16}
#: the eight per-run metrics compared against the C peer with the same stepping
METRICS = ("max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control",
           "total_variation", "integral_squared_error", "final_abs_error", "max_uncertainty_inf_norm")
#: the accuracy contract's metrics (issue 11), compared against the converged reference
CONTRACT = ("max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control",
            "max_uncertainty_inf_norm")


def contract_tolerances() -> tuple[float, float, str]:
    """(rtol, atol, source): smcjax.batch.adaptive's defaults when it defines them."""
    try:
        import smcjax.batch.adaptive as adaptive
    except Exception as exc:  # noqa: BLE001  (any import failure: fall back, say why)
        return FALLBACK_RTOL, FALLBACK_ATOL, f"fallback (smcjax.batch.adaptive: {type(exc).__name__})"
    rtol, atol = getattr(adaptive, "DEFAULT_RTOL", None), getattr(adaptive, "DEFAULT_ATOL", None)
    if rtol is None or atol is None:
        return FALLBACK_RTOL, FALLBACK_ATOL, "fallback (no DEFAULT_RTOL/DEFAULT_ATOL)"
    return float(rtol), float(atol), "smcjax.batch.adaptive.DEFAULT_RTOL/DEFAULT_ATOL"


def adaptive_method_available() -> tuple[bool, str]:
    try:
        from smcjax.batch.dispatch import METHODS
    except Exception as exc:  # noqa: BLE001
        return False, f"smcjax.batch.dispatch does not import ({type(exc).__name__}: {exc})"
    if "adaptive" not in METHODS:
        return False, f"simulate_batch has no method='adaptive' yet (METHODS = {METHODS})"
    return True, ""


def row_gains(row: str, w1_gamma: float | None) -> dict:
    g = dict(c_peer.PAPER_GAINS[ROWS[row]["gains"]])
    if w1_gamma is not None and ROWS[row]["gains"] == "W1":
        g["gamma"] = float(w1_gamma)
    return g


def draws(system: str, n: int, seed: int = 0) -> dict:
    """The actual parameters of ``smcjax sweep SYSTEM --draws n --seed seed``."""
    import numpy as np

    from smcjax.studies.tune import sample_draws

    return {k: np.asarray(v, dtype=float) for k, v in sample_draws(system, n, seed).items()}


def rel_diff(a, b) -> float:
    """max |a − b| / max |b| over draws and components (NaN/inf anywhere: inf)."""
    import numpy as np

    a, b = np.asarray(a, float), np.asarray(b, float)
    b = b[: len(a)]
    a = a[: len(b)]
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return math.inf
    return float(np.max(np.abs(a - b)) / (np.max(np.abs(b)) + 1e-300))


def worst_dev(metrics: dict, ref: dict, names) -> tuple[float, str]:
    devs = {q: rel_diff(metrics[q], ref[q]) for q in names if q in metrics and q in ref}
    if not devs:
        return math.nan, ""
    q = max(devs, key=lambda k: devs[k])
    return devs[q], q


# ---------------------------------------------------------------------------------------------
# engines


def run_cpeer(row: dict, gains: dict, p: dict, t1: float, rtol, atol, repeats: int,
              processes: int | None, method: str = "dopri5") -> dict:
    kw = dict(t1=t1, dt=row["dt"]) if not row["adaptive"] else dict(t1=t1, rtol=rtol, atol=atol, method=method)
    runs, res = [], None
    for _ in range(repeats):
        res = c_peer.simulate(row["system"], row["controller"], gains, p, processes=processes, **kw)
        runs.append(res.wall_s)
    n = len(res.traj_s)
    return dict(runs_s=runs, draws_timed=n, processes=res.processes,
                traj_core_ms=1e3 * float(res.traj_cpu_s.mean()), traj_wall_ms=1e3 * float(res.traj_s.mean()),
                steps=float(statistics.median(res.num_accepted_steps.tolist())),
                rejected=float(statistics.median(res.num_rejected_steps.tolist())),
                diverged=int(res.diverged.sum()),
                metrics={q: res.metrics[q].tolist() for q in METRICS})


def run_numba(gains: dict, p: dict, t1: float, dt: float, repeats: int, k: int) -> dict:
    import numba_peer
    import numpy as np

    sub = {q: v[:k] for q, v in p.items()}
    nom = c_peer.NOMINAL["spherical-pendulum"]
    n_steps = c_peer.fixed_grid_steps(t1, dt)
    t = time.perf_counter()
    numba_peer.simulate_many(nom, {q: v[:1] for q, v in sub.items()}, gains, t1, dt, 1)
    compile_s = time.perf_counter() - t
    runs, rows = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        rows = numba_peer.simulate_many(nom, sub, gains, t1, dt, n_steps)
        runs.append(time.perf_counter() - t)
    m = numba_peer.metrics_dict(rows)
    return dict(compile_s=compile_s, runs_s=runs, draws_timed=k, steps=float(n_steps),
                metrics={q: np.asarray(m[q]).tolist() for q in METRICS})


def run_jax_worker(spec: dict, timeout: float) -> dict:
    """One JAX engine measurement in a fresh process (XLA_FLAGS must precede jax's import)."""
    with tempfile.TemporaryDirectory(prefix="engine-") as d:
        spec_path, out_path = os.path.join(d, "spec.json"), os.path.join(d, "out.json")
        with open(spec_path, "w") as f:
            json.dump(spec, f)
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", spec_path, out_path]
        try:
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"error": f"timed out after {timeout:g} s"}
        if proc.returncode != 0 or not os.path.exists(out_path):
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
            return {"error": f"worker exit {proc.returncode}: {' | '.join(tail)}"}
        with open(out_path) as f:
            return json.load(f)


def _force_host_devices(n: int) -> None:
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", os.environ.get("XLA_FLAGS", ""))
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")


def jax_worker(spec_path: str, out_path: str) -> int:
    """Measure one JAX engine (spec: engine, row, n, t1, rtol, atol, repeats, devices, ...)."""
    with open(spec_path) as f:
        spec = json.load(f)
    _force_host_devices(int(spec["devices"]))
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from smcjax.batch import example_builder, simulate_batch
    from smcjax.batch.adaptive import choose_method
    from smcjax.control.controllers import make_controller
    from smcjax.systems import get_example

    row = ROWS[spec["row"]]
    ex = get_example(row["system"])
    ctrl = make_controller(row["controller"], spec["gains"])
    build = example_builder(ex)
    n, t1, engine = int(spec["n"]), float(spec["t1"]), spec["engine"]
    dt = spec.get("dt", row["dt"])
    p = draws(row["system"], n)
    choice = None
    if engine in ("smcjax-fixed", "smcjax-fixed-c"):
        kw = dict(method="fixed-step", t1=t1, dt=dt, backend="c" if engine == "smcjax-fixed-c" else "xla")
    elif engine in ADAPTIVE_ENGINES:
        if engine in ("smcjax-auto", "smcjax-auto-c"):
            first = build({k: jax.numpy.asarray(v[0]) for k, v in p.items()})
            choice = choose_method(first, ctrl, t1, spec["rtol"], spec["atol"])
        name = choice[0] if choice else "dopri5"
        kw = dict(method="adaptive", adaptive_method=name, t1=t1, rtol=spec["rtol"], atol=spec["atol"],
                  backend="c" if engine.endswith("-c") else "xla", **spec.get("extra", {}))
    elif row["adaptive"]:
        kw = dict(method="diffrax", t1=t1, dt=None, rtol=spec["rtol"], atol=spec["atol"])
    else:
        kw = dict(method="diffrax", t1=t1, dt=dt)
    devices = jax.devices()
    size = math.ceil(n / len(devices) / LANES) * LANES * len(devices)
    mesh = Mesh(np.array(devices), ("draws",))
    pspec = PartitionSpec("draws")

    def local(p):
        res = simulate_batch(build, p, ctrl, **kw)
        out = {q: getattr(res.metrics, q) for q in METRICS}
        out["num_accepted_steps"] = res.num_accepted_steps
        out["diverged"] = res.diverged
        return out

    fn = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=pspec, out_specs=pspec, check_vma=False))
    arrays = {k: jax.device_put(np.concatenate([v, np.repeat(v[-1:], size - n)]),
                                NamedSharding(mesh, pspec)) for k, v in p.items()}
    t = time.perf_counter()
    compiled = fn.lower(arrays).compile()
    compile_s = time.perf_counter() - t
    runs, out = [], None
    for _ in range(int(spec["repeats"])):
        t = time.perf_counter()
        out = {k: np.asarray(v)[:n] for k, v in jax.block_until_ready(compiled(arrays)).items()}
        runs.append(time.perf_counter() - t)
    res = dict(compile_s=compile_s, runs_s=runs, draws_timed=n, devices=len(devices), lanes=size,
               steps=float(np.median(out["num_accepted_steps"])), diverged=int(out["diverged"].sum()),
               metrics={q: out[q].tolist() for q in METRICS})
    if choice is not None:
        res["method"], res["method_reason"] = choice
    with open(out_path, "w") as f:
        json.dump(res, f)
    return 0


def fine_reference(row_name: str, gains: dict, p: dict, t1: float, fine_dt: float, timeout: float,
                   devices: int) -> dict:
    """Contract metrics of a converged fixed-step run (C peer, else the smcjax kernel)."""
    row = ROWS[row_name]
    k = len(next(iter(p.values())))
    t = time.perf_counter()
    if c_peer.available():
        res = c_peer.simulate(row["system"], row["controller"], gains, p, t1=t1, dt=fine_dt)
        metrics = {q: res.metrics[q].tolist() for q in METRICS}
        how = f"C peer, DP5 h={fine_dt:g}, {k} draws"
    else:
        spec = dict(engine="smcjax-fixed", row=row_name, n=k, t1=t1, dt=fine_dt, repeats=1,
                    devices=devices, gains=gains)
        out = run_jax_worker(spec, timeout)
        if "error" in out:
            return {"error": out["error"]}
        metrics = out["metrics"]
        how = f"smcjax fixed-step kernel, DP5 h={fine_dt:g}, {k} draws (no C compiler)"
    return dict(metrics=metrics, how=how, seconds=time.perf_counter() - t)


# ---------------------------------------------------------------------------------------------
# table and driver


def _fmt(x, spec):
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def make_table(rows: list[dict]) -> str:
    head = ("row", "N", "rtol", "engine", "t1 s", "draws", "compile s", "run s", "ms/traj", "ms/10s-traj",
            "x C", "steps", "dev C", "dev fine")
    lines = []
    for r in rows:
        tol = f"{r['rtol']:g}" if r.get("rtol") is not None else "fixed"
        if "error" in r:
            lines.append((r["row"], str(r["N"]), tol, r["engine"], f"{r['t1']:g}", "", "", "NOT MEASURED",
                          "", "", "", "", "", r["error"][:60]))
            continue
        label = r["engine"] + (f" ({r['method']})" if r.get("method") else "")
        lines.append((
            r["row"], str(r["N"]), tol, label, f"{r['t1']:g}", str(r["draws_timed"]),
            _fmt(r.get("compile_s"), ".2f"), f"{r['run_s']:.3f}", f"{r['ms_per_traj']:.3g}",
            f"{r['ms_per_10s_traj']:.3g}" + ("*" if r["t1"] < 10 else ""),
            _fmt(r.get("x_cpeer"), ".2f"), _fmt(r.get("steps"), ".0f"),
            _fmt(r.get("dev_cpeer"), ".1e"),
            _fmt(r.get("dev_fine"), ".1e") + (f" ({r['dev_fine_metric']})" if r.get("dev_fine_metric") else ""),
        ))
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:<{w}}}" if i in (0, 3, 13) else f"{{:>{w}}}" for i, w in enumerate(widths))
    out = [fmt.format(*head), fmt.format(*("-" * w for w in widths))]
    return "\n".join(out + [fmt.format(*line) for line in lines])


def machine_info() -> dict:
    info = dict(python=platform.python_version(), platform=platform.platform(), cpu_count=os.cpu_count(),
                cc=c_peer.compiler())
    try:
        with open("/proc/cpuinfo") as f:
            models = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        info["cpu"] = models[0] if models else None
    except OSError:
        info["cpu"] = None
    for mod in ("jax", "jaxlib", "diffrax", "equinox", "numba", "numpy"):
        try:
            info[mod] = importlib.metadata.version(mod)
        except importlib.metadata.PackageNotFoundError:
            info[mod] = None
    return info


def _finish(rec: dict, res: dict, t1: float) -> dict:
    rec.update({k: v for k, v in res.items() if k != "metrics"})
    rec["run_s"] = statistics.median(res["runs_s"])
    rec["ms_per_traj"] = 1e3 * rec["run_s"] / res["draws_timed"]
    rec["ms_per_10s_traj"] = rec["ms_per_traj"] * 10.0 / t1
    return rec


def speedup_notes(rows: list[dict]) -> list[str]:
    """Issue 11's target ratios that the measured rows allow: W1 at the contract tolerance vs W1
    fixed-step smcjax (goal >= 10x faster), and W1 fixed-step vs the C peer (goal >= 3x faster
    at N >= 1,024, <= 2x slower at 64)."""
    def cost(row, engine, n):
        r = next((r for r in rows if r["row"] == row and r["engine"] == engine and r["N"] == n
                  and "error" not in r), None)
        return None if r is None else r["ms_per_10s_traj"]

    out = []
    for n in sorted({r["N"] for r in rows}):
        fixed = cost("W1-fixed", "smcjax-fixed", n)
        for engine in ADAPTIVE_ENGINES:
            adaptive = cost("W1-adaptive", engine, n)
            if fixed and adaptive:
                out.append(f"N={n}: W1 {engine} at the contract tolerance is {fixed / adaptive:.2f}x faster "
                           f"than W1 fixed-step smcjax (target >= 10x)")
        c = cost("W1-fixed", "cpeer", n)
        for engine, label in (("smcjax-fixed", "XLA loop"), ("smcjax-fixed-c", "generated-C loop")):
            mine = cost("W1-fixed", engine, n)
            if mine and c:
                goal = 1.5 if n >= 1024 else 1.0  # issue 24
                out.append(f"N={n}: W1 fixed-step smcjax ({label}) is {c / mine:.2f}x as fast as the C peer per "
                           f"trajectory (issue 24 target >= {goal:g}x: {'MET' if c / mine >= goal else 'not met'})")
    return out


def _interp_cost(points: list[tuple[float, float]], dev: float) -> tuple[float | None, str]:
    """log–log interpolation of ms/traj at accuracy ``dev`` from (dev_fine, ms) points of one
    engine: (ms, how).  Outside the measured accuracies: where the peer is more accurate than
    ``dev`` at every measured tolerance, its cheapest such point (an upper bound of its cost at
    ``dev``); where it never gets as accurate as ``dev``, None with the reason."""
    pts = sorted((d, ms) for d, ms in points if d > 0 and math.isfinite(d) and ms > 0)
    if not pts:
        return None, "no finite accuracy"
    for (d0, m0), (d1, m1) in zip(pts[:-1], pts[1:], strict=True):
        if d0 <= dev <= d1:
            if d1 == d0:
                return min(m0, m1), "equal accuracy measured"
            w = (math.log(dev) - math.log(d0)) / (math.log(d1) - math.log(d0))
            return math.exp(math.log(m0) + w * (math.log(m1) - math.log(m0))), "interpolated"
    if dev > pts[-1][0]:  # the peer is more accurate at every tolerance measured: its cheapest is a bound
        return pts[-1][1], "upper bound (peer more accurate at every measured tolerance)"
    return None, f"peer never reached dev fine {dev:.1e} (best {pts[0][0]:.1e})"


def equal_accuracy_notes(rows: list[dict]) -> list[str]:
    """Issue 24's adaptive targets: each smcjax engine's cost per trajectory against each C peer's
    at the same accuracy (``dev fine``), per row and N."""
    out = []
    targets = {"crodas5p": 1.5, "cvode": 5.0, "cpeer": 1.0}
    ok = [r for r in rows if "error" not in r and r.get("dev_fine") is not None and r.get("rtol") is not None]
    for row, n in sorted({(r["row"], r["N"]) for r in ok}):
        cell = [r for r in ok if r["row"] == row and r["N"] == n]
        for peer in ("crodas5p", "cvode", "cpeer"):
            pts = [(r["dev_fine"], r["ms_per_traj"]) for r in cell if r["engine"] == peer]
            if not pts:
                continue
            for r in cell:
                if not r["engine"].startswith("smcjax"):
                    continue
                ms, how = _interp_cost(pts, r["dev_fine"])
                label = r["engine"] + (f" ({r['method']})" if r.get("method") else "")
                if ms is None:
                    out.append(f"{row} N={n}: {label} at rtol {r['rtol']:g} (dev fine {r['dev_fine']:.1e}) vs "
                               f"{C_LABELS[peer]}: not comparable ({how})")
                    continue
                x = ms / r["ms_per_traj"]
                goal = targets[peer]
                bound = how.startswith("upper bound")
                verdict = ("undetermined: measure the peer at a looser tolerance" if bound and x >= goal
                           else "MET" if x >= goal else "not met")
                out.append(f"{row} N={n}: {label} at rtol {r['rtol']:g} (dev fine {r['dev_fine']:.1e}, "
                           f"{r['ms_per_traj']:.3g} ms/traj) is {'at most ' if bound else ''}{x:.2f}x as fast as "
                           f"{C_LABELS[peer]} at equal accuracy ({ms:.3g} ms/traj, {how}; target >= {goal:g}x: "
                           f"{verdict})")
    return out


def whole_process(row_name: str, n: int, gains: dict, t1: float, rtol, atol, timeout: float) -> dict:
    """``smcjax sweep`` for the row as a user runs it: fresh process, compile cache off; wall and
    CPU seconds (user + sys of the child), peak RSS."""
    import resource

    row = ROWS[row_name]
    defaults = c_peer.PAPER_GAINS[ROWS[row_name]["gains"]]
    cmd = [sys.executable, "-m", "smcjax.cli", "sweep", row["system"], "--draws", str(n), "--seed", "0",
           "--t1", f"{t1:g}", "--no-progress", "--controller", row["controller"]]
    cmd += [x for k, v in gains.items() if k in defaults for x in ("--gain", f"{k}={v!r}")]
    cmd += ["--rtol", f"{rtol!r}", "--atol", f"{atol!r}"] if row["adaptive"] else ["--dt", f"{row['dt']!r}"]
    with tempfile.TemporaryDirectory(prefix="engine-sweep-") as d:
        # a new user's first sweep: no program cache, no generated-C build in the cache
        env = dict(os.environ, SMCJAX_CACHE_DIR="off", SMCJAX_NATIVE_DIR=os.path.join(d, "native"))
        cmd += ["--out", os.path.join(d, "out")]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
        except subprocess.TimeoutExpired:
            return {"error": f"timed out after {timeout:g} s", "command": "smcjax " + " ".join(cmd[3:-2])}
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    rec = dict(command="smcjax " + " ".join(cmd[3:-2]), wall_s=wall,
               cpu_s=(after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
               max_rss_mb=after.ru_maxrss / 1024.0)
    if proc.returncode != 0:
        rec["error"] = f"exit {proc.returncode}: {(proc.stderr or proc.stdout).strip().splitlines()[-1:]}"
    return rec


README_START, README_END = "<!-- engine-table: start (benchmarks/engine.py --readme) -->", "<!-- engine-table: end -->"


def readme_table(rows: list[dict], whole: list[dict], load, command: str) -> str:
    """The README's performance table: ms per 10-s trajectory and dev fine per engine, one line per
    (row, N, rtol); smcjax's whole-process sweep time where measured."""
    cols = [e for e in ENGINES if any(r["engine"] == e and "error" not in r for r in rows)]
    keys = sorted({(r["row"], r["N"], r.get("rtol") or 0.0) for r in rows},
                  key=lambda k: (list(ROWS).index(k[0]), k[1], -k[2]))
    head = ["row", "N", "rtol", *[e.replace("smcjax-", "smcjax ") for e in cols]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row, n, tol in keys:
        cells = []
        for e in cols:
            r = next((r for r in rows
                      if (r["row"], r["N"], r.get("rtol") or 0.0, r["engine"]) == (row, n, tol, e)), None)
            if r is None:
                cells.append("")
            elif "error" in r:
                cells.append("not measured")
            else:
                d = r.get("dev_fine")
                cells.append(f"{r['ms_per_10s_traj']:.3g}" + ("*" if r["t1"] < 10 else "")
                             + ("" if d is None or not math.isfinite(d) else f" ({d:.0e})"))
        lines.append("| " + " | ".join([row, f"{n:,}", f"{tol:g}" if tol else "fixed", *cells]) + " |")
    text = "\n".join(lines)
    text += (f"\n\nms per 10-s trajectory on all cores (JAX: one host device per core; C: one process per core; "
             "`*` scaled from a shorter horizon), in brackets the worst contract metric's relative deviation from "
             f"a converged fixed-step reference. Load average {load[0][0]:.1f} / {load[1][0]:.1f} (before / after). "
             f"`python {command}`")
    for w in whole:
        if "error" not in w:
            text += (f"\n\nWhole process, `{w['command']}` (empty compile cache): {w['wall_s']:.1f} s wall, "
                     f"{w['cpu_s']:.1f} CPU s, peak RSS {w['max_rss_mb']:.0f} MB.")
    return text


def update_readme(path: str, table: str) -> None:
    with open(path) as f:
        text = f.read()
    i, j = text.find(README_START), text.find(README_END)
    if i < 0 or j < i:
        raise SystemExit(f"{path}: no '{README_START}' ... '{README_END}' block to rewrite")
    with open(path, "w") as f:
        f.write(text[: i + len(README_START)] + "\n" + table + "\n" + text[j:])



def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rows", nargs="+", default=list(DEFAULT_ROWS), choices=list(ROWS))
    p.add_argument("--sizes", nargs="+", type=int, default=[64, 1024, 4096], help="numbers of draws N")
    p.add_argument("--engines", nargs="+", default=list(ENGINES), choices=ENGINES)
    p.add_argument("--t1", type=float, default=10.0, help="horizon in s (default 10)")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per cell (median; default 3)")
    p.add_argument("--rtol", type=float, default=None, help="adaptive rows (default: the contract's)")
    p.add_argument("--atol", type=float, default=None, help="adaptive rows (default: the contract's)")
    p.add_argument("--w1-gamma", type=float, default=None, help="Γ of the W1 rows (paper: 2, or 20)")
    p.add_argument("--devices", type=int, default=os.cpu_count() or 1,
                   help="JAX host devices for the JAX engines (default: all cores)")
    p.add_argument("--processes", type=int, default=None, help="C peer processes (default: all cores)")
    p.add_argument("--numba-draws", type=int, default=16,
                   help="draws timed for numba (serial, cost per draw independent of N; default 16)")
    p.add_argument("--max-n", nargs="*", default=[], metavar="ENGINE=N",
                   help="largest N measured for an engine, e.g. diffrax=1024")
    p.add_argument("--skip", nargs="*", default=[], metavar="ROW=ENGINE",
                   help="cells not run, recorded as 'not measured (skipped)', e.g. W2=smcjax-dp5 (explicit DP5 "
                        "on the stiff row needs ~347k steps per draw)")
    p.add_argument("--adaptive-kw", nargs="*", default=[], metavar="KEY=VALUE",
                   help="extra simulate_batch keywords for smcjax-adaptive (numbers or strings)")
    p.add_argument("--cpeer-draws", nargs="*", default=[], metavar="ROW=K",
                   help="draws the C peer times per row (defaults: "
                        + ", ".join(f"{k} {v}" for k, v in CPEER_DRAWS.items()) + "; others: all N)")
    p.add_argument("--stiff-peer-draws", type=int, default=256, metavar="K",
                   help="draws crodas5p and cvode time at most (cost per draw independent of N; default 256)")
    p.add_argument("--fine-draws", type=int, default=8, help="draws checked against the fine reference (0: none)")
    p.add_argument("--fine-dt", nargs="*", default=[], metavar="ROW=H",
                   help="fixed step of a row's converged reference (defaults: "
                        + ", ".join(f"{k} {v['fine_dt']:g}" for k, v in ROWS.items()) + ")")
    p.add_argument("--rtols", nargs="+", type=float, default=None, metavar="RTOL",
                   help="adaptive rows at each of these rtol (atol scaled alike; default: the contract's)")
    p.add_argument("--whole-process", action="store_true",
                   help="also time `smcjax sweep` per row at the largest N as a user runs it (fresh process, "
                        "no compile cache)")
    p.add_argument("--readme", default=None, metavar="PATH",
                   help="rewrite the table between PATH's engine-table markers from this run")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds per JAX worker (default 3600)")
    p.add_argument("--json", default=os.path.join(HERE, "engine.json"), help="output (default benchmarks/engine.json)")
    p.add_argument("--worker", nargs=2, metavar=("SPEC", "OUT"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        return a
    if a.repeats < 1 or any(n < 1 for n in a.sizes) or not a.t1 > 0:
        p.error("--repeats, --sizes must be >= 1 and --t1 > 0")
    if a.rtols is not None and (a.rtol is not None or any(not 0 < r < 1 for r in a.rtols)):
        p.error("--rtols takes values in (0, 1) and replaces --rtol")

    def pairs(items, opt, conv):
        out = {}
        for it in items:
            key, sep, val = it.partition("=")
            if not sep:
                p.error(f"{opt} takes KEY=VALUE, got {it!r}")
            try:
                out[key] = conv(val)
            except ValueError:
                p.error(f"{opt}: bad value in {it!r}")
        return out

    def num_or_str(v):
        try:
            return int(v) if re.fullmatch(r"[+-]?\d+", v) else float(v)
        except ValueError:
            return v

    a.max_n = pairs(a.max_n, "--max-n", int)
    skips = set()
    for it in a.skip:
        row, sep, engine = it.partition("=")
        if not sep or row not in ROWS or engine not in ENGINES:
            p.error(f"--skip takes ROW=ENGINE with a row of {', '.join(ROWS)} and an engine, got {it!r}")
        skips.add((row, engine))
    a.skip = skips
    a.adaptive_kw = pairs(a.adaptive_kw, "--adaptive-kw", num_or_str)
    a.cpeer_draws = {**CPEER_DRAWS, **pairs(a.cpeer_draws, "--cpeer-draws", int)}
    a.fine_dt = {**{k: v["fine_dt"] for k, v in ROWS.items()}, **pairs(a.fine_dt, "--fine-dt", float)}
    return a


def measure_cell(a, row_name, n, gains, p, rtol, atol, adaptive_ok, adaptive_why, cpeer_cache) -> list[dict]:
    """Every engine on one (row, N); returns the records (errors as NOT MEASURED records).

    The C peer times the first ``a.cpeer_draws[row]`` draws only (when set), once per row:
    ``cpeer_cache`` keeps that run for the row's other N."""
    row = ROWS[row_name]
    recs = []
    for engine in a.engines:
        applies = {"smcjax-fixed": not row["adaptive"], "smcjax-fixed-c": not row["adaptive"],
                   "smcjax-auto": row["adaptive"], "smcjax-auto-c": row["adaptive"],
                   "smcjax-dp5": row["adaptive"], "smcjax-dp5-c": row["adaptive"], "diffrax": True,
                   "numba": row_name == "W1-fixed", "cpeer": True, "crodas5p": row["adaptive"],
                   "cvode": row["adaptive"]}[engine]
        if not applies or n > a.max_n.get(engine, n):
            continue
        rec = dict(row=row_name, N=n, engine=engine, t1=a.t1, rtol=rtol if row["adaptive"] else None,
                   atol=atol if row["adaptive"] else None)
        if (row_name, engine) in a.skip:
            recs.append({**rec, "error": "skipped (--skip)"})
            continue
        if engine in C_ENGINES and not c_peer.available():
            recs.append({**rec, "error": "no C compiler (neither $CC nor cc on PATH)"})
            continue
        if engine == "cvode" and not c_peer.cvode_available():
            recs.append({**rec, "error": "CVODE does not build here (install libsundials-dev or set $SUNDIALS_DIR)"})
            continue
        if engine in ADAPTIVE_ENGINES and not adaptive_ok:
            recs.append({**rec, "error": adaptive_why})
            continue
        if engine == "numba":
            try:
                import numba  # noqa: F401  (optional peer)
            except ImportError:
                recs.append({**rec, "error": "numba is not installed"})
                continue
        print(f"  {row_name} N={n} {engine} ...", flush=True)
        if engine in C_ENGINES:
            k = min(n, a.cpeer_draws.get(row_name, n) if engine == "cpeer" else a.stiff_peer_draws)
            key = (engine, k, rtol)
            if key not in cpeer_cache:
                res = run_cpeer(row, gains, {q: v[:k] for q, v in p.items()}, a.t1, rtol, atol,
                                a.repeats, a.processes, C_ENGINES[engine])
                cpeer_cache[key] = res
            else:
                print(f"    (reusing the C run on the first {k} draws)", flush=True)
            res = cpeer_cache[key]
        elif engine == "numba":
            res = run_numba(gains, p, a.t1, row["dt"], a.repeats, min(n, a.numba_draws))
        else:
            spec = dict(engine=engine, row=row_name, n=n, t1=a.t1, rtol=rtol, atol=atol,
                        repeats=a.repeats, gains=gains, extra=a.adaptive_kw,
                        # the generated-C loop splits the draws over the cores itself (one host device)
                        devices=1 if engine.endswith("-c") else a.devices)
            res = run_jax_worker(spec, a.timeout)
        if "error" in res:
            recs.append({**rec, "error": res["error"]})
            print(f"    NOT MEASURED: {res['error']}", flush=True)
            continue
        rec["_metrics"] = res["metrics"]
        recs.append(_finish(rec, dict(res), a.t1))
        print(f"    {recs[-1]['ms_per_traj']:.3g} ms/traj (run {recs[-1]['run_s']:.3f} s)", flush=True)
    return recs


def check_cell(recs: list[dict], fine: dict | None) -> None:
    """Fill x C, dev C and dev fine of the records of one (row, N) (and drop their metrics)."""
    metrics = {id(r): r.pop("_metrics") for r in recs if "_metrics" in r}
    c = next((r for r in recs if r["engine"] == "cpeer" and id(r) in metrics), None)
    for r in recs:
        if id(r) not in metrics:
            continue
        m = metrics[id(r)]
        if c is not None:
            r["x_cpeer"] = r["ms_per_traj"] / c["ms_per_traj"]
            if r["engine"] not in ("crodas5p", "cvode"):  # another integrator: dev fine says it
                r["dev_cpeer"], r["dev_cpeer_metric"] = worst_dev(m, metrics[id(c)], METRICS)
        if fine is not None and "error" not in fine:
            r["dev_fine"], r["dev_fine_metric"] = worst_dev(m, fine["metrics"], CONTRACT)


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.worker:
        return jax_worker(*a.worker)
    rtol0, atol0, tol_source = contract_tolerances()
    rtol = a.rtol if a.rtol is not None else rtol0
    atol = a.atol if a.atol is not None else atol0
    adaptive_ok, adaptive_why = adaptive_method_available()
    load0, t_start = os.getloadavg(), time.perf_counter()
    notes = [f"adaptive rows: rtol={rtol:g}, atol={atol:g} ({tol_source if a.rtol is None else 'user'}); "
             "smcjax-auto: choose_method's pick (in brackets), smcjax-dp5 and cpeer: explicit DP5(4)"]
    if "SMCJAX_NATIVE_DIR" not in os.environ:  # the workers share one empty build cache: a -c engine's
        # first cell's compile includes the cc build, later cells of the same step reuse it
        os.environ["SMCJAX_NATIVE_DIR"] = tempfile.mkdtemp(prefix="engine-native-")
        notes.append("generated-C engines (-c): one empty build cache for the run; the first cell of each "
                     "step's compile includes its cc build, later cells (other N, rtol) reuse it")
    build = None
    if c_peer.available():
        with tempfile.TemporaryDirectory() as d:
            build = c_peer.build(directory=d, force=True)  # timed compile (the cached one is used to run)
        c_peer.build()
        notes.append(f"cpeer: `{' '.join(build.command[:-4])} ...` compile {build.compile_s:.2f} s; "
                     f"{a.processes or os.cpu_count()} processes; 'traj_core_ms' = mean CPU time of one "
                     "trajectory inside its process (one core)")
    else:
        notes.append("cpeer: NOT MEASURED (no C compiler: neither $CC nor cc on PATH)")
    if not adaptive_ok:
        notes.append(f"smcjax-adaptive: NOT MEASURED ({adaptive_why})")
    print(f"engine benchmark: rows {a.rows}, N {a.sizes}, t1 {a.t1:g} s, engines {a.engines}", flush=True)
    rows, whole = [], []
    for row_name in a.rows:
        row = ROWS[row_name]
        gains = row_gains(row_name, a.w1_gamma)
        p_all = draws(row["system"], max(a.sizes))
        fine, cpeer_cache = None, {}
        if a.fine_draws > 0:
            k = min(a.fine_draws, max(a.sizes))
            print(f"  {row_name}: fine reference on {k} draws ...", flush=True)
            fine = fine_reference(row_name, gains, {q: v[:k] for q, v in p_all.items()}, a.t1,
                                  a.fine_dt[row_name], a.timeout, a.devices)
            notes.append(f"{row_name} fine reference: " + fine.get("how", f"NOT MEASURED ({fine.get('error')})")
                         + (f" ({fine['seconds']:.1f} s)" if "seconds" in fine else ""))
        tols = [(r, r * atol / rtol) for r in a.rtols] if a.rtols and row["adaptive"] else [(rtol, atol)]
        for n in sorted(set(a.sizes)):
            p = {q: v[:n] for q, v in p_all.items()}
            for rt, at in tols:
                recs = measure_cell(a, row_name, n, gains, p, rt, at, adaptive_ok, adaptive_why, cpeer_cache)
                check_cell(recs, fine)
                rows.extend(recs)
                if a.whole_process and n == max(a.sizes) and (rt, at) == tols[len(tols) // 2]:
                    print(f"  {row_name} N={n} rtol={rt:g}: whole process `smcjax sweep` ...", flush=True)
                    w = whole_process(row_name, n, gains, a.t1, rt, at, a.timeout)
                    whole.append({"row": row_name, "N": n, "rtol": rt if row["adaptive"] else None, **w})
                    took = w["error"] if "error" in w else f"{w['wall_s']:.1f} s wall, {w['cpu_s']:.1f} CPU s"
                    print(f"    {took}", flush=True)
    load1, wall = os.getloadavg(), time.perf_counter() - t_start
    notes += speedup_notes(rows)
    notes += equal_accuracy_notes(rows)
    for r in rows:
        if r.get("method_reason") and r["method_reason"] not in " ".join(notes):
            notes.append(f"{r['row']} smcjax-auto: {r['method_reason']}")
    notes += [
        "ms/traj: median wall time of one timed call / draws timed (all cores for JAX engines and "
        "cpeer; numba: one core); ms/10s-traj scales it to a 10-s trajectory (* = from t1 < 10 s; "
        "exact for fixed steps, approximate for adaptive ones).",
        "x C: ms/traj over the C peer's at the same row and N (> 1: slower than C).",
        "steps: median accepted steps per draw.  dev C: max scale-relative difference of the 8 "
        "metrics vs the C peer (same stepping); dev fine: that of the contract metrics vs the "
        "converged fixed-step reference (worst metric in brackets).",
        f"load average before/after: {load0[0]:.2f} / {load1[0]:.2f}; total wall {wall:.0f} s",
    ]
    for w in whole:
        notes.append(f"whole process, `{w['command']}`: " + (w["error"] if "error" in w else
                     f"{w['wall_s']:.1f} s wall, {w['cpu_s']:.1f} CPU s, peak RSS {w['max_rss_mb']:.0f} MB"))
    table = make_table(rows)
    print()
    print(table)
    print()
    print("\n".join(notes))
    command = " ".join(["benchmarks/engine.py", *(argv if argv is not None else sys.argv[1:])])
    if a.readme:
        update_readme(a.readme, readme_table(rows, whole, (load0, load1), command))
        print(f"rewrote the engine table in {a.readme}")
    if a.json:
        result = dict(command=command,
                      settings=dict(rows=a.rows, sizes=a.sizes, engines=a.engines, t1=a.t1, repeats=a.repeats,
                                    rtol=rtol, atol=atol, rtols=a.rtols, w1_gamma=a.w1_gamma, devices=a.devices,
                                    processes=a.processes, fine_draws=a.fine_draws, fine_dt=a.fine_dt,
                                    row_defs=ROWS),
                      machine=machine_info(), load_average=[load0, load1], wall_s=wall,
                      compile_cpeer_s=None if build is None else build.compile_s,
                      rows=rows, whole_process=whole, table=table, notes=notes,
                      sundials=c_peer.sundials_version())
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
