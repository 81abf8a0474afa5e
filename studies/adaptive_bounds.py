"""Adaptive bounds (issue 23): the fixed continuous SMC with Γ wrong or right against Γ̂(t) adapted,
and why ΔE of Table 1 barely moves with Γ.

    python studies/adaptive_bounds.py sweeps [--systems NAME ...] [--draws N] [--t1 T] [--seed S] [--out DIR]
                                             [--sample-period TS --noise-q SIGMA --sub-step DT]
    python studies/adaptive_bounds.py table1 [--t1 T] [--dt H] [--out DIR]

``sweeps``: on each system, the same uncertain draws (the project's uncertainty set,
:data:`smcjax.studies.uncertainty.DEFAULT_SPREADS`) under
  * the fixed law with the bound under-estimated ten times, the paper's, and over-estimated ten
    times (spherical: diag-smc Eq. (38), Γ = 0.2 / 2 / 20; triple: matrix-smc Eq. (47),
    Γ = 4 / 40 / 400 with λ_M = 30), and
  * the adaptive law started from the under-estimate (adaptive-diag-smc, Γ̂(0) = 0.2; triple:
    adaptive-matrix-smc, Γ̂(0) = λ_M Γ/10 = 120, its registry band 0.005 and κ = 1e7, and once more
    with the class defaults band 0.5, κ = 1e5), registry gains otherwise.
Reports q99 and max of max_t‖e‖∞ with the sweep summary's bootstrap CIs, ΔE = Σ_i ∫|u_i| dt
(Eq. (58)), the total variation of u (chattering), and for the adaptive law Γ̂_max, Γ̂(t1) against
each draw's true max_t‖δq̈‖∞ (Eq. (20)).  Writes DIR/sweeps_SYSTEM.md / .json and one sweep folder per row.
Spherical steps: DP5 at h = 1e-4, except Γ = 20 at h = 5e-5 (its loop rate ≈ 3.3e4 /s is outside DP5's
stability region at 1e-4: the step guard refuses it).  Triple: the adaptive kernel at the paper's
tolerances (the guard picks Rodas5P for the stiff gains).

``table1``: the paper's spherical set-up (Sect. 4.1, its actual draw, b = 10, k = 5, ε = 1e-3,
μ = 0.1/0.3, η = 0): ΔE(Γ) for Γ over a log grid (one batched run), dΔE/dΓ by forward-mode autodiff
through the same fixed-step run, the split of m_i u_i (Eq. (38)) into the Γ-term Γ s_i/(ε μ_m) and the
r/D term (b_i ė_i + k_i e_i)/D_i along the run, and the scale of s as Γ grows.  Writes DIR/table1.md / .json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

SYSTEMS = ("spherical-pendulum", "triple-pendulum")


def configurations(system: str) -> list[dict]:
    """The rows of the sweep table of ``system``: (label, controller, gains overrides, step)."""
    from smcjax.systems import get_example

    ex = get_example(system)
    if system == "spherical-pendulum":
        base, rows = ex.gains["diag-smc"], []
        for g, dt in ((0.2, 1e-4), (2.0, 1e-4), (20.0, 5e-5)):
            rows.append({"label": f"diag-smc Γ={g:g}", "controller": "diag-smc", "gains": {**base, "gamma": g},
                         "dt": dt})
        rows.append({"label": "adaptive-diag-smc Γ̂(0)=0.2", "controller": "adaptive-diag-smc",
                     "gains": dict(ex.gains["adaptive-diag-smc"]), "dt": 1e-4})
        return rows
    base, rows = ex.gains["matrix-smc"], []
    for g in (4.0, 40.0, 400.0):
        rows.append({"label": f"matrix-smc Γ={g:g}", "controller": "matrix-smc", "gains": {**base, "gamma": g},
                     "dt": None})
    rows.append({"label": "adaptive-matrix-smc Γ̂(0)=120", "controller": "adaptive-matrix-smc",
                 "gains": dict(ex.gains["adaptive-matrix-smc"]), "dt": None})
    # the class defaults (band 0.5 ε, κ = 1e5): ‖s‖∞ stays inside that band, so Γ̂ never grows
    rows.append({"label": "adaptive-matrix-smc Γ̂(0)=120 band=0.5", "controller": "adaptive-matrix-smc",
                 "gains": {**ex.gains["adaptive-matrix-smc"], "band": 0.5, "adapt_rate": 1e5}, "dt": None})
    return rows


def row_of(label: str, result, wall: float) -> dict:
    import numpy as np

    from smcjax.studies.stats import describe

    a, ok = result.arrays, ~result.arrays["diverged"]
    if not ok.any():  # e.g. the paper's Γ at 1 kHz: every draw diverged, nothing to describe
        return {"label": label, "draws": int(ok.size), "diverged": int(ok.size), "wall_s": wall,
                **{k: float("nan") for k in ("max_e_q50", "max_e_q99", "max_e_max", "dE_q50", "dE_q99", "tv_q50",
                                             "tv_q99", "true_bound_q50", "true_bound_max", "gain_max_q50",
                                             "gain_final_q50", "fraction_gain_final_above_bound")},
                "max_e_q99_ci95": [float("nan")] * 2, "gain_max_over_bound_q01_q50_q99": [float("nan")] * 3}
    e = describe(np.max(a["max_abs_error"], axis=1)[ok])
    de = describe(np.sum(a["control_cost"], axis=1)[ok], bootstrap=False)
    tv = describe(np.sum(a["total_variation"], axis=1)[ok], bootstrap=False)
    dq = a["max_uncertainty_inf_norm"][ok]
    gmax, gfin = a["adapted_gain_max"][ok], a["adapted_gain_final"][ok]
    return {
        "label": label, "draws": int(a["diverged"].size), "diverged": int((~ok).sum()),
        "max_e_q50": e["q50"], "max_e_q99": e["q99"], "max_e_q99_ci95": e["q99_ci95"], "max_e_max": e["max"],
        "dE_q50": de["q50"], "dE_q99": de["q99"], "tv_q50": tv["q50"], "tv_q99": tv["q99"],
        "true_bound_q50": float(np.quantile(dq, 0.5)), "true_bound_max": float(dq.max()),
        "gain_max_q50": float(np.quantile(gmax, 0.5)), "gain_final_q50": float(np.quantile(gfin, 0.5)),
        # per draw: the adapted (or fixed) gain against the draw's own max_t ‖δq̈‖∞
        "gain_max_over_bound_q01_q50_q99": np.quantile(gmax / dq, [0.01, 0.5, 0.99]).tolist(),
        "fraction_gain_final_above_bound": float(np.mean(gfin > dq)),
        "wall_s": wall,
    }


def _g(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.3g}" for x in v) + "]"
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def sweeps(args) -> None:
    import numpy as np

    from smcjax.studies.sweep import run_sweep

    os.makedirs(args.out, exist_ok=True)
    implementation = None
    if args.sample_period is not None:  # the digital controller (issue 21): held u, measured q with noise
        from smcjax.closedloop.implementation import Implementation

        implementation = Implementation(args.sample_period, noise={"q": args.noise_q} if args.noise_q else None)
    digital = "" if implementation is None else (f", sampled at Ts = {args.sample_period:g} s, position noise "
                                                 f"σ = {args.noise_q:g}, sub-steps <= {args.sub_step:g} s")
    for system in args.systems:
        rows, first = [], None
        for cfg in configurations(system):
            folder = os.path.join(args.out, system, cfg["label"].split(" ")[0] + "_" + cfg["label"].split("=")[-1])
            print(f"== {system} / {cfg['label']} -> {folder}", flush=True)
            t0 = time.perf_counter()
            r = run_sweep(system, cfg["controller"], cfg["gains"], draws=args.draws, seed=args.seed, t1=args.t1,
                          dt=cfg["dt"] if implementation is None else args.sub_step, chunk=args.chunk, out=folder,
                          progress=False, implementation=implementation)
            if first is None:
                first = r
            else:  # the same draws for every row
                for k, v in r.params().items():
                    if not np.array_equal(v, first.params()[k]):
                        raise RuntimeError(f"{cfg['label']}: parameter draws differ")
            rows.append(row_of(cfg["label"], r, time.perf_counter() - t0))
            print("   " + ", ".join(f"{k}={_g(v)}" for k, v in rows[-1].items() if k != "label"), flush=True)
        cols = ("label", "draws", "diverged", "max_e_q50", "max_e_q99", "max_e_q99_ci95", "max_e_max", "dE_q50",
                "dE_q99", "tv_q50", "true_bound_q50", "gain_max_q50", "gain_final_q50",
                "gain_max_over_bound_q01_q50_q99", "fraction_gain_final_above_bound", "wall_s")
        lines = [f"# {system}: fixed bound vs adaptive bound, {args.draws} draws, t1 = {args.t1} s, seed {args.seed}"
                 + digital,
                 "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(_g(r[c]) for c in cols) + " |" for r in rows]
        with open(os.path.join(args.out, f"sweeps_{system}.md"), "w") as f:
            f.write("\n".join(lines) + "\n")
        with open(os.path.join(args.out, f"sweeps_{system}.json"), "w") as f:
            json.dump(rows, f, indent=2)
        print("\n".join(lines), flush=True)


def table1(args) -> None:
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import smcjax as s

    ex = s.get_example("spherical-pendulum")
    gains = dict(ex.gains["diag-smc"])  # the paper's: b 10, k 5, ε 1e-3, μ 0.1/0.3, η 0
    problem = ex.problem()
    t1, dt = args.t1, args.dt
    gammas = np.array([0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0])
    t0 = time.perf_counter()
    ctrls = eqx.filter_vmap(lambda g: s.DiagonalSMC(**{**gains, "gamma": g}))(jnp.asarray(gammas))
    b = s.simulate_batch(lambda p: problem, jnp.zeros(len(gammas)), ctrls, batch_controller=True, t1=t1, dt=dt,
                         method="fixed-step")
    dE = np.asarray(b.metrics.control_cost)  # (G, 3)
    emax = np.max(np.asarray(b.metrics.max_abs_error), axis=1)
    wall_sweep = time.perf_counter() - t0

    def total_dE(g):
        c = s.DiagonalSMC(**{**gains, "gamma": g})
        r = s.simulate_batch(lambda p: problem, jnp.zeros(1), c, t1=t1, dt=dt, method="fixed-step")
        return jnp.sum(r.metrics.control_cost)

    t0 = time.perf_counter()
    grads = {float(g): float(jax.jacfwd(total_dE)(jnp.asarray(g))) for g in (2.0, 20.0)}
    wall_grad = time.perf_counter() - t0

    # the split of m_i u_i (Eq. (38)) along the paper's Γ = 2 and 20 runs
    split = {}
    for g in (2.0, 20.0):
        c = s.DiagonalSMC(**{**gains, "gamma": g})
        n_pts = int(round(t1 / dt))
        ts = jnp.linspace(0.0, t1, n_pts + 1)
        tr = s.simulate(problem, c, t1=t1, dt=dt, save_ts=ts).trajectory
        e, ed, u = np.asarray(tr.e), np.asarray(tr.e_dot), np.asarray(tr.u)
        h = np.diff(np.asarray(ts))[:, None]
        e_int = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (e[1:] + e[:-1]) * h, axis=0)])
        w = gains["b"] * ed + gains["k"] * e
        sv = ed + gains["b"] * e + gains["k"] * e_int
        D = np.where(sv * w >= 0, gains["mu_min"], gains["mu_max"])
        m = float(ex.nominal_params["m"])
        g_term = -g / (gains["eps"] * gains["mu_min"]) * sv / m  # the Γ-term of u (Eq. (38)), an acceleration
        w_term = -w / D / m  # the r/D term
        integ = lambda x: np.sum(0.5 * (np.abs(x[1:]) + np.abs(x[:-1])) * h, axis=0)  # noqa: E731
        # the equivalent control: ë = δq̈ + (m/m_a) u (Eq. (19) with M = m I) vanishes for u_eq = −(m_a/m) δq̈
        u_eq = -float(ex.actual_params["m"]) / m * np.asarray(tr.dqdd)
        split[g] = {"dE_total": integ(u).tolist(), "dE_gamma_term": integ(g_term).tolist(),
                    "dE_rD_term": integ(w_term).tolist(), "dE_equivalent_control": integ(u_eq).tolist(),
                    "max_abs_u_minus_u_eq": float(np.max(np.abs(u - u_eq)[len(u) // 10:])),
                    "max_abs_s": np.max(np.abs(sv), axis=0).tolist(),
                    "rms_s": np.sqrt(np.mean(sv ** 2, axis=0)).tolist(),
                    "u_minus_terms_max": float(np.max(np.abs(u - g_term - w_term)))}
    out = {"set_up": {"t1": t1, "dt": dt, "gains": gains, "actual": dict(ex.actual_params)},
           "gammas": gammas.tolist(), "dE": dE.tolist(), "dE_total": dE.sum(axis=1).tolist(),
           "max_e": emax.tolist(), "d_dE_total_d_gamma": grads, "split": {str(k): v for k, v in split.items()},
           "wall_s": {"sweep": wall_sweep, "grad": wall_grad}}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "table1.json"), "w") as f:
        json.dump(out, f, indent=2)
    lines = [f"# Table 1 set-up: ΔE(Γ), t1 = {t1} s, DP5 h = {dt}", "",
             "| Γ | ΔE_x | ΔE_y | ΔE_z | ΔE_total | max_t‖e‖∞ |", "|---|---|---|---|---|---|"]
    lines += [f"| {g:g} | " + " | ".join(f"{x:.6g}" for x in row) + f" | {row.sum():.6g} | {em:.3g} |"
              for g, row, em in zip(gammas, dE, emax, strict=True)]
    lines += ["", "dΔE_total/dΓ (forward-mode autodiff): " + ", ".join(f"Γ={k:g}: {v:.4g}" for k, v in grads.items()),
              "", "| Γ | ΔE_total (u) | ∫|Γ-term| | ∫|r/D term| | ∫|u_eq| | max|u − u_eq| (t > t1/10) | max|s_i| "
              "| rms s_i |", "|---|---|---|---|---|---|---|---|"]
    for g, d in split.items():
        lines.append(f"| {g:g} | {sum(d['dE_total']):.5g} | {sum(d['dE_gamma_term']):.5g} | "
                     f"{sum(d['dE_rD_term']):.5g} | {sum(d['dE_equivalent_control']):.5g} | "
                     f"{d['max_abs_u_minus_u_eq']:.3g} | {_g(d['max_abs_s'])} | {_g(d['rms_s'])} |")
    with open(os.path.join(args.out, "table1.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    sw = sub.add_parser("sweeps")
    sw.add_argument("--systems", nargs="+", choices=SYSTEMS, default=["spherical-pendulum"])
    sw.add_argument("--draws", type=int, default=1000)
    sw.add_argument("--t1", type=float, default=2.0)
    sw.add_argument("--seed", type=int, default=0)
    sw.add_argument("--chunk", type=int, default=1000)
    sw.add_argument("--out", default="adaptive-bounds-study", metavar="DIR")
    sw.add_argument("--sample-period", type=float, default=None, metavar="TS",
                    help="run every row as a digital controller sampled at TS s (default: continuous)")
    sw.add_argument("--noise-q", type=float, default=0.0, metavar="SIGMA",
                    help="with --sample-period: position measurement noise σ (rad or m)")
    sw.add_argument("--sub-step", type=float, default=1e-4, metavar="DT",
                    help="with --sample-period: the largest integration sub-step (s)")
    t1p = sub.add_parser("table1")
    t1p.add_argument("--t1", type=float, default=10.0, help="horizon in s (the paper's t_f = 10)")
    t1p.add_argument("--dt", type=float, default=5e-5, help="DP5 step (Γ = 20 needs ≤ ~7e-5)")
    t1p.add_argument("--out", default="adaptive-bounds-study", metavar="DIR")
    args = p.parse_args(argv)

    import jax

    from smcjax.studies.sweep import use_cpu_devices

    use_cpu_devices("auto")
    jax.config.update("jax_enable_x64", True)
    (sweeps if args.command == "sweeps" else table1)(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
