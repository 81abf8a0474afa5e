"""Benchmark: time and memory of one tuning step (forward + backward) against the forward alone.

The step is the one ``smcjax tune`` takes (:func:`smcjax.studies.tune.tune`): ``jax.value_and_grad`` of
the batch loss of :func:`smcjax.studies.tune.make_batch_loss` — N uncertain draws of the paper's
spherical pendulum (Sect. 4.1) under the diagonal continuous SMC (Eqs. (34)-(35)), simulated
with Dormand–Prince 5 at a fixed step through ``jax.vmap(simulate)`` (diffrax, gradients by
``RecursiveCheckpointAdjoint``), default loss (normalised ISE with the ΔE ≤ ΔE(paper) penalty,
Eq. (58)) — with respect to the tuned gains θ = (b, k, ε, η) at the paper's gains.

Each mode runs in its own subprocess so that its memory is its own:

* ``forward``             ``jax.jit(loss)``;
* ``grad[checkpoints=C]`` ``jax.jit(jax.value_and_grad(loss))`` with
                          ``RecursiveCheckpointAdjoint(checkpoints=C)`` (``auto``: diffrax's
                          default, ≈ log(max_steps)).

Reported: compile time (``lower().compile()``), the median of ``--repeats`` timed calls, XLA's
compiled ``memory_analysis()`` (temporary buffers; arguments + outputs), the process's peak RSS,
and the RSS growth during the timed calls (sampled every 2 ms from ``/proc/self/statm``).

    python benchmarks/gradient.py                       # 8 draws, t1 = 1 s, dt = 2e-4
    python benchmarks/gradient.py --draws 8 --t1 1 --dt 2e-4 --checkpoints auto 100 1000 \\
        --json benchmarks/gradient.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time

SYSTEM = "spherical-pendulum"
CONTROLLER = "diag-smc"


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class RssSampler:
    """Peak resident set size while the ``with`` block runs (sampled every ``period`` s)."""

    def __init__(self, period: float = 0.002):
        self.period = period
        self.peak = 0
        self._stop = threading.Event()

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(self.period)

    def __enter__(self):
        self.start = _rss_bytes()
        self.peak = self.start
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())


def worker(mode: str, checkpoints, draws: int, t1: float, dt: float, repeats: int) -> dict:
    import resource

    import diffrax
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from smcjax.studies.tune import (
        DEFAULT_TUNED,
        GainParametrisation,
        LossSpec,
        make_batch_loss,
        reference_scales,
        sample_draws,
    )
    from smcjax.systems import get_example

    ex = get_example(SYSTEM)
    gains = dict(ex.gains[CONTROLLER])
    tuned = DEFAULT_TUNED[CONTROLLER]
    param = GainParametrisation(CONTROLLER, tuned, {k: v for k, v in gains.items() if k not in tuned})
    theta = param.theta({k: gains[k] for k in tuned})
    p = sample_draws(SYSTEM, draws, seed=0)
    solver = diffrax.Dopri5()
    scales = reference_scales(SYSTEM, CONTROLLER, gains, p, dict(t1=t1, dt=dt, solver=solver))
    adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints)
    loss = make_batch_loss(SYSTEM, param, LossSpec(), scales,
                           sim_kwargs=dict(t1=t1, dt=dt, adjoint=adjoint, solver=solver))
    fn = jax.jit(loss) if mode == "forward" else jax.jit(jax.value_and_grad(loss, has_aux=True))
    t = time.perf_counter()
    compiled = fn.lower(theta, p).compile()
    compile_s = time.perf_counter() - t
    mem = compiled.memory_analysis()
    runs = []
    with RssSampler() as rss:
        for _ in range(repeats):
            t = time.perf_counter()
            out = jax.block_until_ready(compiled(theta, p))
            runs.append(time.perf_counter() - t)
    if mode == "forward":
        value, aux = out
        grad = None
    else:
        (value, aux), grad = out
    res = dict(
        mode=mode, checkpoints=checkpoints, compile_s=compile_s, runs_s=runs,
        run_s=statistics.median(runs), loss=float(value),
        diverged_draws=int(jnp.sum(aux["diverged"])),
        xla_temp_bytes=getattr(mem, "temp_size_in_bytes", None),
        xla_argument_output_bytes=(getattr(mem, "argument_size_in_bytes", 0)
                                   + getattr(mem, "output_size_in_bytes", 0)),
        peak_rss_bytes=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        rss_growth_during_runs_bytes=rss.peak - rss.start,
    )
    if grad is not None:
        g = {k: np.asarray(v).tolist() for k, v in grad.items()}
        res["grad"] = g
        res["grad_finite"] = bool(all(np.all(np.isfinite(np.asarray(v))) for v in grad.values()))
    return res


def _spawn(mode, checkpoints, a) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", mode,
           "auto" if checkpoints is None else str(checkpoints), "--draws", str(a.draws),
           "--t1", str(a.t1), "--dt", str(a.dt), "--repeats", str(a.repeats)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return json.loads(out.stdout.strip().splitlines()[-1])


def _mb(x):
    return "—" if x is None else f"{x / 2**20:.3g}"


def make_table(rows, fwd_s) -> str:
    head = ("mode", "compile s", "run s", "x forward", "XLA temp MB", "XLA args+out MB",
            "peak RSS MB", "RSS growth MB")
    lines = []
    for r in rows:
        name = r["mode"] if r["mode"] == "forward" else (
            f"grad[checkpoints={'auto' if r['checkpoints'] is None else r['checkpoints']}]")
        lines.append((name, f"{r['compile_s']:.1f}", f"{r['run_s']:.3f}",
                      f"{r['run_s'] / fwd_s:.2f}", _mb(r["xla_temp_bytes"]),
                      _mb(r["xla_argument_output_bytes"]), _mb(r["peak_rss_bytes"]),
                      _mb(r["rss_growth_during_runs_bytes"])))
    w = [max(len(h), *(len(x[i]) for x in lines)) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:<{v}}}" if i == 0 else f"{{:>{v}}}" for i, v in enumerate(w))
    return "\n".join([fmt.format(*head), fmt.format(*("-" * v for v in w))]
                     + [fmt.format(*x) for x in lines])


def _grad_agreement(rows) -> str:
    """Largest relative difference of the gradients between the grad rows (same math)."""
    import numpy as np

    if len(rows) < 2:
        return "gradient agreement: one grad row only"
    ref = rows[0]["grad"]
    worst = 0.0
    for r in rows[1:]:
        for k, v in ref.items():
            a, b = np.asarray(r["grad"][k]), np.asarray(v)
            worst = max(worst, float(np.max(np.abs(a - b)) / (np.max(np.abs(b)) + 1e-300)))
    return f"gradient agreement between checkpoint settings: max relative difference {worst:.1e}"


def _checkpoints(s: str):
    if s == "auto":
        return None
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"checkpoints must be 'auto' or an integer >= 1, got {s}")
    return v


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--draws", type=int, default=8, help="draws in the batch (default 8)")
    p.add_argument("--t1", type=float, default=1.0, help="horizon in s (default 1)")
    p.add_argument("--dt", type=float, default=2e-4, help="fixed step (default 2e-4, as smcjax tune)")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per mode (default 3)")
    p.add_argument("--checkpoints", nargs="+", type=_checkpoints, default=[None, 100],
                   help="RecursiveCheckpointAdjoint checkpoints per grad row: 'auto' or N "
                        "(default: auto 100)")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--worker", nargs=2, metavar=("MODE", "CHECKPOINTS"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.draws < 1 or a.repeats < 1 or not (a.t1 > 0 and a.dt > 0):
        p.error("--draws and --repeats must be >= 1, --t1 and --dt > 0")
    if a.worker:
        mode, ck = a.worker
        print(json.dumps(worker(mode, _checkpoints(ck), a.draws, a.t1, a.dt, a.repeats)))
        return 0
    steps = int(round(a.t1 / a.dt))
    print(f"one tuning step: {SYSTEM}/{CONTROLLER}, {a.draws} draws, t1={a.t1:g} s, dt={a.dt:g} "
          f"({steps} Dopri5 steps), float64, repeats={a.repeats}", flush=True)
    t0 = time.perf_counter()
    rows = [_spawn("forward", None, a)]
    print(f"  forward: {rows[0]['run_s']:.3f} s", flush=True)
    for ck in a.checkpoints:
        rows.append(_spawn("grad", ck, a))
        print(f"  grad[checkpoints={'auto' if ck is None else ck}]: {rows[-1]['run_s']:.3f} s",
              flush=True)
    fwd = rows[0]["run_s"]
    table = make_table(rows, fwd)
    notes = ["backward/forward: value_and_grad / forward = "
             + ", ".join(f"{r['run_s'] / fwd:.2f} (checkpoints="
                         f"{'auto' if r['checkpoints'] is None else r['checkpoints']})"
                         for r in rows[1:]),
             "XLA temp: compiled.memory_analysis().temp_size_in_bytes (buffers live inside the "
             "computation); peak RSS includes compilation; RSS growth: during the timed calls.",
             f"loss at the paper gains: {rows[0]['loss']:.6g} (grad rows: "
             + ", ".join(f"{r['loss']:.6g}" for r in rows[1:]) + "); gradients finite: "
             + ", ".join(str(r.get("grad_finite")) for r in rows[1:]),
             _grad_agreement(rows[1:]),
             f"load average: {os.getloadavg()[0]:.2f} (shared machine: timings are noisy); "
             f"total wall {time.perf_counter() - t0:.0f} s"]
    print()
    print(table)
    print()
    print("\n".join(notes))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(settings=dict(system=SYSTEM, controller=CONTROLLER, draws=a.draws,
                                         t1=a.t1, dt=a.dt, repeats=a.repeats,
                                         checkpoints=a.checkpoints),
                           rows=rows, table=table, notes=notes), f, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
