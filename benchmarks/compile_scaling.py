"""Benchmark: compile cost of the sweep and tuning programs against the number of joints (issue 20).

For each system and engine it builds the program a default sweep (or tuning step) compiles and
reports, separately,

* ``trace_s``: ``jax.jit(f).lower(args)`` (tracing, the jaxpr rewrites, lowering to StableHLO);
* ``ops``: the number of StableHLO operations in the lowered module (``lowered.as_text()``) and
  ``chars`` its length — load-independent measures of the program XLA gets;
* ``compile_s``: ``lowered.compile()`` (XLA), and ``hlo_ops`` the instructions of the optimised HLO.

Systems: ``chainN`` — an N-link spatial chain generated here (:func:`chain_xml`: a turret about z,
then pitch joints about y with a roll about x every third joint, capsule links, damping and
armature; its tip draws the default 3-D circle), ``arm4`` — tests/models/arm4.toml (4 joints), the
paper's ``triple-pendulum`` / ``spherical-pendulum``, or any SYSTEM string.

Engines (``--engines``):

* ``rodas5p``, ``dopri5``: ``simulate_batch(method="adaptive", adaptive_method=...)`` with the
  system's rtol/atol (what ``smcjax sweep`` runs; auto picks Rodas5P for the stiff default gains);
* ``dp5``: ``simulate_batch(method="fixed-step", dt=1e-4)`` (the scalarised DP5 kernel);
* ``diffrax``: ``simulate_batch(method="diffrax")`` (``jax.vmap(simulate)``, Dopri5 + PID);
* ``grad``: the tuning step ``smcjax tune`` compiles on the adaptive kernel (Rodas5P): ``jax.jacfwd``
  over the 4 tuned gains (b, k, ε, η) of the mean ISE (forward mode, 4 tangents, as
  ``plan_gradients`` picks for ≤ 8 inputs);
* ``grad-rev``: ``jax.grad`` of the same loss through the Rodas5P kernel's checkpointed loop
  (``gradients="reverse"``);
* ``grad-dp5``: ``jax.grad`` of the same loss through the fixed-step kernel (``lower_linalg=False``,
  reverse mode, as ``plan_gradients`` sets up for a fixed step).

Each (system, engine) runs in its own subprocess with ``--timeout`` seconds (a compile that does
not finish is reported as such); rows go to stdout and, with ``--json``, to a file.

    python benchmarks/compile_scaling.py --systems chain2 chain4 chain6 --engines rodas5p dopri5 dp5 diffrax grad
    python benchmarks/compile_scaling.py --systems arm4 --engines rodas5p --no-compile   # HLO size only
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
ARM4 = os.path.join(ROOT, "tests", "models", "arm4.toml")


def chain_xml(n: int) -> str:
    """An n-link spatial chain: joint 0 a turret about z, then pitch joints about y, every third
    one a roll about x; links 0.3 m → 0.1 m, masses 1.5 kg → 0.3 kg; tip site ``tip``."""
    axes = ["0 0 1"] + ["1 0 0" if k % 3 == 0 else "0 1 0" for k in range(1, n)]
    lengths = [0.1] + [max(0.1, 0.4 - 0.05 * k) for k in range(1, n)]
    body = f'<site name="tip" pos="{lengths[-1]:.3f} 0 0"/>'
    for k in reversed(range(n)):
        L = lengths[k]
        frm = f"0 0 0 0 0 {L:.3f}" if k == 0 else f"0 0 0 {L:.3f} 0 0"
        pos = "0 0 0.1" if k == 0 else (f"0 0 {lengths[0]:.3f}" if k == 1 else
                                         f"{lengths[k - 1]:.3f} 0 0")
        mass = max(0.3, 1.5 - 0.2 * k)
        body = (f'<body name="link{k}" pos="{pos}"><joint name="j{k}" axis="{axes[k]}"/>'
                f'<geom fromto="{frm}" mass="{mass:.2f}"/>{body}</body>')
    motors = "".join(f'<motor joint="j{k}"/>' for k in range(n))
    return (f'<mujoco model="chain{n}"><compiler angle="radian"/><option gravity="0 0 -9.81"/>'
            '<default><joint type="hinge" damping="0.1" armature="0.02"/>'
            '<geom type="capsule" size="0.03" contype="0" conaffinity="0"/></default>'
            f'<worldbody>{body}</worldbody><actuator>{motors}</actuator></mujoco>')


def chain_q0(n: int) -> list[float]:
    base = [0.2, -0.4, 1.1, 0.6, -0.5, 0.7, 0.3, -0.6]
    return [base[k % len(base)] for k in range(n)]


def chain_study(n: int, folder: str) -> str:
    """Write chainN.xml and a study file (the arm4.toml set-up) to ``folder``; the study's path."""
    xml = os.path.join(folder, f"chain{n}.xml")
    with open(xml, "w") as f:
        f.write(chain_xml(n))
    toml = os.path.join(folder, f"chain{n}.toml")
    with open(toml, "w") as f:
        f.write(f'name = "chain{n}"\n[system]\nmjcf = "chain{n}.xml"\n[initial]\nq0 = {chain_q0(n)}\n'
                '[task]\npoint = "tip"\nkind = "circle"\nperiod = 2.0\n[actual_factor]\n"mass:*" = 1.2\n'
                '[spread]\n"mass:*" = 0.2\n"damping:*" = 0.2\n'
                '[simulation]\nt1 = 0.5\nrtol = 1e-6\natol = 1e-9\n')
    return toml


def system_spec(name: str, folder: str) -> str:
    m = re.fullmatch(r"chain(\d+)", name)
    if m:
        return chain_study(int(m.group(1)), folder)
    return ARM4 if name == "arm4" else name


def draws_of(example, draws: int, seed: int = 0):
    """``draws`` actual parameter sets: the example's default spread (uniform, around the actual
    values) — the shape of a sweep's chunk."""
    import numpy as np

    from smcjax.studies.uncertainty import default_spread
    center = dict(example.actual_params)
    spread = default_spread(example)
    rng = np.random.default_rng(seed)
    out = {}
    for k, c in center.items():
        f = next((v for pat, v in spread.items() if re.fullmatch(pat.replace("*", ".*"), k)), 0.0)
        out[k] = c * (1 + f * rng.uniform(-1, 1, draws))
    return out


def build_program(spec: str, engine: str, draws: int, t1: float):
    """``(f, args, info)``: the function to lower and its arguments."""
    import jax
    import jax.numpy as jnp

    from smcjax.batch.dispatch import example_builder, simulate_batch
    from smcjax.control.controllers import make_controller
    from smcjax.systems.loader import resolve_system

    ex = resolve_system(spec)
    name = ex.default_controller
    gains = dict(ex.gains[name])
    ctrl = make_controller(name, gains)
    build = example_builder(ex)
    params = {k: jnp.asarray(v) for k, v in draws_of(ex, draws).items()}
    rtol, atol = ex.rtol or 1e-6, ex.atol or 1e-9
    n = int(ex.problem().n)
    info = {"n": n, "draws": draws, "t1": t1, "controller": name}
    if engine in ("rodas5p", "dopri5", "diffrax", "dp5"):
        kw = ({"method": "adaptive", "adaptive_method": engine, "rtol": rtol, "atol": atol, "dt": None}
              if engine in ("rodas5p", "dopri5") else
              {"method": "diffrax", "rtol": rtol, "atol": atol, "dt": None} if engine == "diffrax" else
              {"method": "fixed-step", "dt": 1e-4})

        def f(p):
            r = simulate_batch(build, p, ctrl, t1=t1, **kw)
            return r.metrics, r.num_steps
        return f, (params,), info
    tuned = ("b", "k", "eps", "eta")
    theta = jnp.asarray([gains[k] for k in tuned])

    def loss(th, p, **kw):
        c = make_controller(name, {**gains, **{k: th[i] for i, k in enumerate(tuned)}})
        r = simulate_batch(build, p, c, t1=t1, **kw)
        return jnp.mean(jnp.sum(r.metrics.integral_squared_error, axis=-1))

    ad = {"method": "adaptive", "adaptive_method": "rodas5p", "rtol": rtol, "atol": atol, "dt": None}
    if engine == "grad":
        return (lambda th, p: jax.jacfwd(lambda x: loss(x, p, **ad))(th)), (theta, params), info
    if engine == "grad-rev":
        return (lambda th, p: jax.grad(lambda x: loss(x, p, **ad, gradients="reverse"))(th)), (theta, params), info
    if engine == "grad-dp5":
        kw = {"method": "fixed-step", "dt": 1e-4, "lower_linalg": False}
        return (lambda th, p: jax.grad(lambda x: loss(x, p, **kw))(th)), (theta, params), info
    raise SystemExit(f"unknown engine {engine!r}")


def count_ops(text: str) -> int:
    """StableHLO operations in a lowered module's text (one ``stablehlo.``/``chlo.``/``func.call`` a line)."""
    return len(re.findall(r"^\s*(?:%\S+ = )?\"?(?:stablehlo|chlo|mhlo|func\.call|call)\b", text, re.M))


def measure(spec: str, engine: str, draws: int, t1: float, compile_: bool, run: bool) -> dict:
    import jax
    jax.config.update("jax_enable_x64", True)
    t = time.perf_counter()
    f, args, info = build_program(spec, engine, draws, t1)
    setup_s = time.perf_counter() - t
    t = time.perf_counter()
    lowered = jax.jit(f).lower(*args)
    trace_s = time.perf_counter() - t
    text = lowered.as_text()
    row = {**info, "engine": engine, "setup_s": round(setup_s, 2), "trace_s": round(trace_s, 2),
           "ops": count_ops(text), "chars": len(text)}
    if compile_:
        t = time.perf_counter()
        compiled = lowered.compile()
        row["compile_s"] = round(time.perf_counter() - t, 2)
        hlo = compiled.as_text() or ""
        row["hlo_ops"] = len(re.findall(r"^\s*\S+ = ", hlo, re.M))
        if run:
            out = compiled(*args)
            jax.block_until_ready(out)
            t = time.perf_counter()
            out = compiled(*args)
            jax.block_until_ready(out)
            row["run_s"] = round(time.perf_counter() - t, 3)
            row["result"] = [[float(v) for v in x.reshape(-1)] for x in jax.tree_util.tree_leaves(out)]
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--systems", nargs="+", default=["chain2", "chain4", "chain6"])
    ap.add_argument("--engines", nargs="+", default=["rodas5p", "dopri5", "dp5", "diffrax", "grad"])
    ap.add_argument("--draws", type=int, default=8)
    ap.add_argument("--t1", type=float, default=0.01)
    ap.add_argument("--no-compile", action="store_true", help="lower only (HLO size, no XLA compile)")
    ap.add_argument("--run", action="store_true", help="also time one call after the compile")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--one", nargs=2, metavar=("SYSTEM", "ENGINE"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        row = measure(a.one[0], a.one[1], a.draws, a.t1, not a.no_compile, a.run)
        print("ROW " + json.dumps(row), flush=True)
        return
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for system in a.systems:
            spec = system_spec(system, folder)
            for engine in a.engines:
                cmd = [sys.executable, __file__, "--one", spec, engine, "--draws", str(a.draws),
                       "--t1", str(a.t1)] + (["--no-compile"] if a.no_compile else []) + (["--run"] if a.run else [])
                env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
                t = time.perf_counter()
                try:
                    p = subprocess.run(cmd, capture_output=True, text=True, timeout=a.timeout, env=env)
                    found = [ln[4:] for ln in p.stdout.splitlines() if ln.startswith("ROW ")]
                    row = json.loads(found[0]) if found else {"error": (p.stderr or p.stdout)[-600:]}
                except subprocess.TimeoutExpired:
                    row = {"error": f"timed out after {a.timeout:g} s"}
                row = {"system": system, "engine": engine, **row,
                       "process_s": round(time.perf_counter() - t, 1), "load": round(os.getloadavg()[0], 1)}
                rows.append(row)
                print(json.dumps(row), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"argv": sys.argv[1:], "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
