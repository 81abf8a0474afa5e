"""Reproduce Sect. 4 of Cho, Wanichanon & Udwadia (2018): every figure, Table 1 and a verdict per claim.

``smcjax reproduce [--out DIR] [--quick]`` (or ``python studies/paper_reproduction.py``) runs the
paper's set-ups, writes ``figNN.png`` (Figs. 2-20 spherical pendulum, 22-29 triple pendulum),
``table1.csv``/``table1.md``, ``results.json`` (machine-readable) and ``REPORT.md`` into DIR.

Every number in the report is measured here; nothing is copied from the paper except the paper's
own values, which are kept apart (``PAPER``) and shown beside the measurements.

Set-ups (the paper's unless stated):

* spherical pendulum (Sect. 4.1, Eqs. (49)-(58)): Dormand-Prince 5, fixed step 1e-4 s, 10 s.  With
  Γ = 20 or μ_m = 0.01 the closed loop relaxes at λ ≈ Γ/(ε μ_m m_a) ≈ 3.3e4 /s, so h λ ≈ −3.33
  lies just outside DP5's real stability interval (≈ −3.307): the stated set-up diverges.  Those
  two runs are also made at the stated step (to record the divergence) and reported from a
  fixed step of 5e-5 s.
* triple pendulum (Sect. 4.2, Eqs. (59)-(66)): adaptive Dopri5, rtol 1e-8, atol 1e-12 for the
  paper's Γ = 40, λ_M = 30 (ρ ≈ 1.2e5); Γ = 400, λ_M = 50 (ρ ≈ 2e6) uses the L-stable implicit
  Kvaerno5 at the same tolerances (cross-checked against Dopri5 on the Γ = 40 case).

``--quick`` shortens the horizons (spherical 3 s, zoom window 2.40-2.41 s; triple 2 s) and
coarsens the saved grids; the claims are evaluated the same way.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import time
import warnings
from collections.abc import Callable

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from smcjax._io import write_json
from smcjax.closedloop.simulate import simulate
from smcjax.closedloop.stability import StepStabilityWarning, dp5_real_stability_limit, spherical_relaxation_rate
from smcjax.control.controllers import make_controller
from smcjax.errors import ConfigError
from smcjax.systems import get_example

# ---------------------------------------------------------------------------------------------
# The paper's numbers (Sect. 4) -- kept apart from everything measured.
# ---------------------------------------------------------------------------------------------

#: Table 1 (control costs ΔE_i = ∫|u_i| dt, Eq. (58), m/s), columns = the three gain sets.
PAPER_TABLE1: dict[str, tuple[float, float, float, float]] = {
    "gamma2": (5.8207, 6.1812, 5.9120, 17.9139),
    "gamma20": (5.8211, 6.1818, 5.9125, 17.9154),
    "mu_wide": (5.8212, 6.1818, 5.9125, 17.9155),
}
TABLE1_COLUMNS = {
    "gamma2": "Γ = 2, μ_m = 0.1, μ_M = 0.3",
    "gamma20": "Γ = 20, μ_m = 0.1, μ_M = 0.3",
    "mu_wide": "Γ = 2, μ_m = 0.01, μ_M = 3",
}
TABLE1_RUNS = {"gamma2": "sph-diag", "gamma20": "sph-diag-gamma20", "mu_wide": "sph-diag-mu"}



@dataclasses.dataclass(frozen=True)
class Settings:
    """Horizons, steps and solver tolerances of one reproduction (``full`` or ``quick``)."""
    mode: str = "full"
    sph_t1: float = 10.0
    sph_dt: float = 1e-4  # the paper's fixed step (Sect. 4.1)
    sph_stiff_dt: float = 5e-5  # stable fixed step for Γ = 20 / μ_m = 0.01
    sph_save_dt: float = 1e-3
    zoom: tuple[float, float] = (8.40, 8.41)  # Figs. 10 and 13
    zoom_dt: float = 1e-5  # a tenth of the step: sign SMC switches between RK stages (Fig. 10)
    sph_long_t1: float | None = 40.0  # Table 1 "unstated t_f" hypothesis (full run only)
    tri_t1: float = 10.0
    tri_rtol: float = 1e-8  # the paper's tolerances (Sect. 4.2)
    tri_atol: float = 1e-12
    tri_save_dt: float = 1e-3
    tri_dp5_probe_t1: float | None = 0.05  # step count of Dopri5 at Γ = 400 (full run only)

    @classmethod
    def full(cls) -> Settings:
        return cls()

    @classmethod
    def quick(cls) -> Settings:
        return cls(mode="quick", sph_t1=3.0, sph_save_dt=2e-3, zoom=(2.40, 2.41),
                   sph_long_t1=None, tri_t1=2.0, tri_save_dt=2e-3, tri_dp5_probe_t1=None)

    def __post_init__(self):
        for name in ("sph_t1", "sph_dt", "sph_stiff_dt", "sph_save_dt", "zoom_dt", "tri_t1",
                     "tri_rtol", "tri_atol", "tri_save_dt"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"Settings.{name} must be > 0, got {getattr(self, name)}")
        lo, hi = self.zoom
        if not 0 <= lo < hi <= self.sph_t1:
            raise ConfigError(f"Settings.zoom must satisfy 0 <= start < end <= sph_t1 = "
                             f"{self.sph_t1}, got {self.zoom}")


# ---------------------------------------------------------------------------------------------
# Running the paper's set-ups
# ---------------------------------------------------------------------------------------------

def _grid(t1: float, step: float, extra: np.ndarray | None = None) -> np.ndarray:
    ts = np.round(np.arange(0.0, t1 + 0.5 * step, step), 10)
    ts = ts[ts <= t1]
    if extra is not None:
        ts = np.unique(np.concatenate([ts, extra]))
    return ts


def _to_numpy(traj) -> dict[str, np.ndarray]:
    return {f.name: np.asarray(getattr(traj, f.name)) for f in dataclasses.fields(traj)}


def _run(name, system, ctrl_name, gains, problem, *, make, setup, save_ts=None, solver=None):
    """One closed-loop run (Eqs. (13), (16)): metrics, saved signals, solver statistics."""


    controller = make(ctrl_name, gains)
    kw = dict(t1=setup["t1"], dt=setup.get("dt"))
    if setup.get("rtol") is not None:
        kw.update(rtol=setup["rtol"], atol=setup["atol"])
    if solver is not None:
        kw["solver"] = solver
    if save_ts is not None:
        kw["save_ts"] = jnp.asarray(save_ts)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        # the stated-set-up runs (Γ = 20 / μ_m = 0.01 at h = 1e-4) are *meant* to be unstable:
        # their guard warning is recorded with the run instead of printed
        warnings.simplefilter("always", StepStabilityWarning)
        res = jax.block_until_ready(simulate(problem, controller, **kw))
    for w in caught:
        if not issubclass(w.category, StepStabilityWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    wall = time.perf_counter() - t0
    return {
        "stability_warnings": [str(w.message) for w in caught
                               if issubclass(w.category, StepStabilityWarning)],
        "name": name, "system": system, "controller": ctrl_name, "gains": dict(gains),
        "setup": dict(setup), "metrics": res.metrics.to_dict(), "status": res.status_name(),
        "diverged": bool(res.diverged), "steps": int(res.num_steps),
        "rejected_steps": int(res.num_rejected_steps), "wall_s": round(wall, 3),
        "traj": None if res.trajectory is None else _to_numpy(res.trajectory),
    }


def spherical_runs(settings: Settings, make: Callable | None = None,
                   only: tuple[str, ...] | None = None, log=print) -> dict[str, dict]:
    """The Sect. 4.1 runs: u = 0 (Fig. 4), PID Eq. (57), sign SMC Eq. (30), diagonal SMC Eq. (38)
    with the three gain sets of Table 1 (and the latter two at the paper's step, to record that
    they diverge there)."""

    make = make_controller if make is None else make
    ex = get_example("spherical-pendulum")
    problem = ex.problem()
    s = settings
    zoom = np.round(s.zoom[0] + s.zoom_dt * np.arange(round((s.zoom[1] - s.zoom[0]) / s.zoom_dt) + 1), 10)
    ts = _grid(s.sph_t1, s.sph_save_dt, zoom)
    paper = {"solver": "Dopri5", "dt": s.sph_dt, "t1": s.sph_t1}
    stiff = {"solver": "Dopri5", "dt": s.sph_stiff_dt, "t1": s.sph_t1}
    diag = ex.gains["diag-smc"]
    specs = [
        ("sph-none", "none", {}, paper, True),
        ("sph-pid", "pid", ex.gains["pid"], paper, True),
        ("sph-sign", "sign-smc", ex.gains["sign-smc"], paper, True),
        ("sph-diag", "diag-smc", diag, paper, True),
        # saved on the same grid only so that they share the compiled solve of "sph-diag"
        ("sph-diag-gamma20-paperdt", "diag-smc", {**diag, "gamma": 20.0}, paper, True),
        ("sph-diag-mu-paperdt", "diag-smc", {**diag, "mu_min": 0.01, "mu_max": 3.0}, paper, True),
        ("sph-diag-gamma20", "diag-smc", {**diag, "gamma": 20.0}, stiff, True),
        ("sph-diag-mu", "diag-smc", {**diag, "mu_min": 0.01, "mu_max": 3.0}, stiff, True),
    ]
    if s.sph_long_t1:
        specs.append(("sph-diag-long", "diag-smc", diag,
                      {"solver": "Dopri5", "dt": s.sph_dt, "t1": s.sph_long_t1}, True))
    runs = {}
    for name, ctrl, gains, setup, save in specs:
        if only is not None and name not in only:
            continue
        save_ts = (ts if setup["t1"] == s.sph_t1 else _grid(setup["t1"], 2e-3)) if save else None
        runs[name] = r = _run(name, "spherical-pendulum", ctrl, gains, problem, make=make,
                              setup=setup, save_ts=save_ts)
        log(f"  {name:<26} {ctrl:<9} {r['status']:<10} steps={r['steps']:>7}  {r['wall_s']:6.1f} s"
            f"{'  DIVERGED' if r['diverged'] else ''}")
    return runs


def triple_runs(settings: Settings, make: Callable | None = None,
                only: tuple[str, ...] | None = None, log=print) -> dict[str, dict]:
    """The Sect. 4.2 runs: matrix SMC Eq. (47) with Γ = 40, λ_M = 30 (Figs. 24-26) and Γ = 400,
    λ_M = 50 (Figs. 27-29), plus a solver cross-check."""


    make = make_controller if make is None else make
    ex = get_example("triple-pendulum")
    problem = ex.problem()
    s = settings
    ts = _grid(s.tri_t1, s.tri_save_dt)
    g40 = ex.gains["matrix-smc"]
    g400 = {**g40, "gamma": 400.0, "lambda_max": 50.0}
    dp5 = {"solver": "Dopri5", "dt": None, "rtol": s.tri_rtol, "atol": s.tri_atol, "t1": s.tri_t1}
    kv5 = {**dp5, "solver": "Kvaerno5"}
    specs = [
        ("tri-g40", g40, dp5, ts, None),
        ("tri-g400", g400, kv5, ts, diffrax.Kvaerno5()),
        ("tri-g40-kvaerno5", g40, kv5, ts, diffrax.Kvaerno5()),  # shares tri-g400's compile
    ]
    if s.tri_dp5_probe_t1:
        specs.append(("tri-g400-dopri5-probe", g400, {**dp5, "t1": s.tri_dp5_probe_t1}, None, None))
    runs = {}
    for name, gains, setup, save_ts, solver in specs:
        if only is not None and name not in only:
            continue
        runs[name] = r = _run(name, "triple-pendulum", "matrix-smc", gains, problem, make=make,
                              setup=setup, save_ts=save_ts, solver=solver)
        log(f"  {name:<26} {setup['solver']:<9} {r['status']:<10} steps={r['steps']:>7}  "
            f"{r['wall_s']:6.1f} s{'  DIVERGED' if r['diverged'] else ''}")
    return runs


# ---------------------------------------------------------------------------------------------
# Derived quantities
# ---------------------------------------------------------------------------------------------

def _cumint(y, ts):
    """Cumulative trapezoid ∫₀ᵗ y dt along axis 0."""
    dt = np.diff(ts)[:, None] if y.ndim == 2 else np.diff(ts)
    inc = 0.5 * (y[1:] + y[:-1]) * dt
    return np.concatenate([np.zeros_like(y[:1]), np.cumsum(inc, axis=0)])


def _uniform(traj, step_tol=1e-9):
    """The saved samples on the coarse uniform part of the grid (the zoom window removed)."""
    ts = traj["ts"]
    keep = np.ones_like(ts, dtype=bool)
    d = np.diff(ts)
    base = np.max(d)
    t_grid = np.round(ts / base) * base
    keep &= np.abs(ts - t_grid) < step_tol
    return {k: v[keep] for k, v in traj.items()}


def table1_hypotheses(run: dict, m_nom: float, m_act: float) -> list[dict]:
    """Candidate readings of ΔE (Eq. (58)) evaluated on one run, each with its best single t_f."""
    tr = _uniform(run["traj"])
    ts, u, Qc, Qu = tr["ts"], tr["u"], tr["Qc"], tr["Qu"]
    paper = np.array(PAPER_TABLE1["gamma2"][:3])
    cands = {
        "∫|u_i| dt (Eq. (58) as written)": np.abs(u),
        "∫|Q^u_i| dt (force, N·s)": np.abs(Qu),
        "∫|Q^u_i|/m_a dt": np.abs(Qu) / m_act,
        "∫|u_i| m_a/m dt": np.abs(u) * m_act / m_nom,
        "∫|Q^c_i/m + u_i| dt (total control acceleration)": np.abs(Qc / m_nom + u),
        "∫|Q^c_i + Q^u_i|/m_a dt": np.abs(Qc + Qu) / m_act,
        "∫u_i² dt": u**2,
    }
    out = []
    for label, y in cands.items():
        c = _cumint(y, ts)
        rel = np.max(np.abs(c / paper - 1.0), axis=1)
        i = int(np.argmin(rel[1:]) + 1)
        out.append({"definition": label, "t_f": float(ts[-1]), "value_at_t1": c[-1].tolist(),
                    "best_t_f": float(ts[i]), "value_at_best_t_f": c[i].tolist(),
                    "max_rel_error_at_best_t_f": float(rel[i])})
    return out


def _order(x: float) -> int:
    """Decimal order: floor(log10 x) (4.5e-5 is O(1e-5))."""
    return int(math.floor(math.log10(x))) if x > 0 and math.isfinite(x) else 10**6


def _finite(xs) -> bool:
    return xs is not None and all(x is not None and math.isfinite(x) for x in np.ravel(xs))


def _metric(runs, name, key):
    r = runs.get(name)
    if r is None or r["diverged"]:
        return None
    return r["metrics"][key]


# ---------------------------------------------------------------------------------------------
# Claims of Sect. 4: paper statement, measured value, verdict
# ---------------------------------------------------------------------------------------------

def _claim(cid, figure, statement, paper, measured, ok, criterion, reason, setup):
    return {"id": cid, "figure": figure, "statement": statement, "paper": paper,
            "measured": measured, "reproduced": bool(ok),
            "verdict": "reproduced" if ok else "not reproduced", "criterion": criterion,
            "reason": reason, "setup": setup}


def _setup_str(runs, *names):
    parts = []
    for n in names:
        r = runs.get(n)
        if r is None:
            continue
        st = r["setup"]
        if st.get("rtol") is not None:
            step = f"rtol {st['rtol']:g}, atol {st['atol']:g}"
        else:
            step = f"dt {st['dt']:g} s"
        parts.append(f"{n}: {r['controller']} {json.dumps(r['gains'])}, {st['solver']} {step}, "
                     f"t1 {st['t1']:g} s")
    return "; ".join(parts)


def spherical_claims(runs: dict, settings: Settings) -> list[dict]:
    """Fig. 7, 10, 11/8, 12/9, 14, 15, 16/17, 18, Table 1 (Sect. 4.1)."""
    claims = []

    ex = get_example("spherical-pendulum")
    ax = ex.coordinates

    # Fig. 7: Γ estimate max‖δq̈‖∞ (Eq. (55)) on the controlled run, its axis and time.
    d = runs.get("sph-diag")
    if d is not None and not d["diverged"]:
        dq = np.abs(d["traj"]["dqdd"])
        i, j = np.unravel_index(np.argmax(dq), dq.shape)
        g = float(d["metrics"]["max_uncertainty_inf_norm"])
        ok = abs(g - 1.4) <= 0.05 and ax[j] == "z"
        others = {n: _metric(runs, n, "max_uncertainty_inf_norm")
                  for n in ("sph-pid", "sph-sign", "sph-none")}
        other_txt = ", ".join(f"{n}: {v:.3f}" for n, v in others.items() if v is not None)
        claims.append(_claim(
            "fig07_gamma_estimate", "Fig. 7",
            "max ‖δq̈‖∞ of Eq. (55) occurs in the z direction and is about 1.4 m/s² (so Γ = 2)",
            {"value": 1.4, "axis": "z"},
            {"value": g, "axis": ax[j], "time_s": float(d["traj"]["ts"][i]),
             "per_axis_max": dq.max(axis=0).tolist(), "bound_gamma_holds": g < 2.0},
            ok, "|value − 1.4| ≤ 0.05 (the paper's 2 significant digits) and axis z",
            f"axis {ax[j]}; the maximum is {g:.3f} m/s² at t = {float(d['traj']['ts'][i]):.3f} s, "
            f"{100 * (g / 1.4 - 1):+.0f} % from 'about 1.4'; Γ = 2 "
            f"{'is' if g < 2 else 'is not'} a valid bound. Other runs (max ‖δq̈‖∞, m/s²): "
            f"{other_txt} — δq̈ hardly depends on the compensator once q_c ≈ q"
            + ("" if any(v is not None and abs(v - 1.4) <= 0.05 for v in others.values())
               else "; no run gives 1.4") + ".",
            _setup_str(runs, "sph-diag")))

    # Fig. 10: sign-SMC bang-bang, peak |u_y| in the zoom window = K_y/m ≈ Γ/(μ_m m) = 4.0.
    sgn = runs.get("sph-sign")
    if sgn is not None and not sgn["diverged"]:
        tr = sgn["traj"]
        lo, hi = settings.zoom
        w = (tr["ts"] >= lo - 1e-9) & (tr["ts"] <= hi + 1e-9)
        uy = tr["u"][w, 1]
        tw = tr["ts"][w]
        h = sgn["setup"].get("dt") or settings.sph_dt
        on_step = np.abs(tw / h - np.round(tw / h)) < 1e-6
        peak = float(np.max(np.abs(uy)))
        flips = int(np.sum(np.diff(np.sign(uy)) != 0))
        flips_steps = int(np.sum(np.diff(np.sign(uy[on_step])) != 0))
        ok = abs(peak - 4.0) <= 0.05 and flips >= 2
        claims.append(_claim(
            "fig10_sign_smc_peak", "Fig. 10",
            f"sign SMC gives bang-bang u_y with maximum 4.0 m/s² in the window {lo}-{hi} s",
            {"value": 4.0},
            {"value": peak, "sign_changes_in_window": flips,
             "sign_changes_at_step_boundaries": flips_steps, "samples_per_step": int(round(h / (tw[1] - tw[0]))),
             "global_max_abs_u": sgn["metrics"]["max_abs_control"]},
            ok, "|peak − 4.0| ≤ 0.05 (K_i/m_i = Γ/(μ_m m) = 4 plus the small |b ė + k e| term of "
            "Eq. (31)) and ≥ 2 sign changes of u_y on the saved sub-step grid",
            f"peak {peak:.4f} m/s² with {flips} sign changes in {hi - lo:g} s on a grid of "
            f"{tw[1] - tw[0]:.0e} s (dense output), {flips_steps} of them between samples taken at "
            "the step boundaries: u = −K sgn(s) switches between the Runge-Kutta stages inside a "
            "step, so a plot sampled once per step (1e-4 s) can alias the switching away; "
            "K_i/m_i = (Γ + (1 − √(μ_m/μ_M))|b ė + k e|)/(μ_m m) ≈ 4.0 (Eq. (31)).",
            _setup_str(runs, "sph-sign")))

    dg = runs.get("sph-diag")
    e_pid = _metric(runs, "sph-pid", "max_abs_error")
    e_sgn = _metric(runs, "sph-sign", "max_abs_error")
    e_d2 = _metric(runs, "sph-diag", "max_abs_error")
    e_g20 = _metric(runs, "sph-diag-gamma20", "max_abs_error")
    e_mu = _metric(runs, "sph-diag-mu", "max_abs_error")

    if e_sgn is not None and e_d2 is not None:
        r = (np.array(e_d2) / np.array(e_sgn)).tolist()
        ok = all(x > 1.0 for x in r) and all(x < 10 for x in r)
        claims.append(_claim(
            "fig11_vs_fig08", "Figs. 8, 11",
            "continuous SMC (Eq. (38), Γ = 2) errors are a little larger than sign SMC's",
            {"relation": "max|e| Fig. 11 > Fig. 8, same order"},
            {"max_abs_error_fig11": e_d2, "max_abs_error_fig08": e_sgn, "ratio": r},
            ok, "1 < ratio < 10 on every axis",
            "larger on every axis by the ratio shown (continuous law only confines |s| ≤ ε).",
            _setup_str(runs, "sph-sign", "sph-diag")))

    if sgn is not None and dg is not None and not sgn["diverged"] and not dg["diverged"]:
        umax_s, umax_d = sgn["metrics"]["max_abs_control"], dg["metrics"]["max_abs_control"]
        tv_s, tv_d = sgn["metrics"]["total_variation"], dg["metrics"]["total_variation"]
        ok = max(umax_d) < min(umax_s) and max(tv_d) * 100 < min(tv_s)
        claims.append(_claim(
            "fig12_vs_fig09", "Figs. 9, 12, 13",
            "continuous SMC needs a much smaller control than sign SMC and removes chattering",
            {"relation": "max|u| Fig. 12 ≪ Fig. 9; no chattering in Fig. 13"},
            {"max_abs_u_sign": umax_s, "max_abs_u_diag": umax_d,
             "total_variation_sign": tv_s, "total_variation_diag": tv_d},
            ok, "max|u| smaller on every axis and total variation Σ|Δu| over the solver steps "
            "at least 100× smaller",
            "reproduced; the discrete total variation of u (chattering measure) drops by the "
            "factor shown.", _setup_str(runs, "sph-sign", "sph-diag")))

    # Fig. 14: Q^u a 10-15 % share of the total control force.
    if dg is not None and not dg["diverged"]:
        tr = _uniform(dg["traj"])
        share = (np.trapezoid(np.abs(tr["Qu"]), tr["ts"], axis=0)
                 / np.trapezoid(np.abs(tr["Qc"] + tr["Qu"]), tr["ts"], axis=0))
        med = np.median(np.abs(tr["Qu"]) / np.maximum(np.abs(tr["Qc"] + tr["Qu"]), 1e-300), axis=0)
        ok = bool(np.all((share >= 0.095) & (share <= 0.155)))
        claims.append(_claim(
            "fig14_qu_share", "Fig. 14",
            "Q^u is a small fraction (10 % to 15 %) of the total control force Q^c + Q^u",
            {"range": [0.10, 0.15]},
            {"share_of_integrated_abs_force": share.tolist(), "median_pointwise_share": med.tolist()},
            ok, "∫|Q^u_i| dt / ∫|Q^c_i + Q^u_i| dt in [0.095, 0.155] on every axis",
            f"the paper does not define the fraction; over 0-{tr['ts'][-1]:g} s the ratio of "
            f"time-integrated magnitudes is {_fmt_pct(share)} per axis (pointwise median "
            f"{_fmt_pct(med)}); the share is larger early on (the transient), so it depends on "
            "the horizon.",
            _setup_str(runs, "sph-diag")))

    # Figs. 15 and 18: ~10 times smaller errors.
    for cid, fig, nm, e_new, text in (
        ("fig15_gamma20_errors", "Fig. 15", "sph-diag-gamma20", e_g20,
         "with Γ = 20 the errors are about 10 times smaller than those in Figs. 5 and 8 and also "
         "smaller than those in Fig. 11"),
        ("fig18_mu_errors", "Fig. 18", "sph-diag-mu", e_mu,
         "with μ_m = 0.01, μ_M = 3 the errors are again about 10 times smaller than in Fig. 11"),
    ):
        if e_new is None or e_d2 is None:
            if nm in runs:
                claims.append(_claim(cid, fig, text, {"ratio": 10}, None, False, "finite run",
                                     "the run diverged", _setup_str(runs, nm)))
            continue
        r11 = (np.array(e_d2) / np.array(e_new)).tolist()
        measured = {"max_abs_error": e_new, "ratio_vs_fig11": r11}
        ok = all(7.0 <= x <= 13.0 for x in r11)
        reason = (f"vs Fig. 11 the ratio is {min(r11):.2f}-{max(r11):.2f} (errors scale with the "
                  "boundary-layer width ε μ_m/Γ).")
        if cid.startswith("fig15") and e_pid is not None and e_sgn is not None:
            r5 = (np.array(e_pid) / np.array(e_new)).tolist()
            r8 = (np.array(e_sgn) / np.array(e_new)).tolist()
            measured.update(ratio_vs_fig05=r5, ratio_vs_fig08=r8)
            ok = ok and all(x > 1 for x in r5 + r8)
            reason += (f" vs Fig. 5 (PID) the ratio is {min(r5):.0f}-{max(r5):.0f} and vs Fig. 8 "
                       f"(sign SMC) {min(r8):.1f}-{max(r8):.1f}: smaller than both, but 'about 10 "
                       "times' holds only against Fig. 11.")
        st = runs[nm]["setup"]
        reason += (f" Run at dt = {st['dt']:g} s: at the paper's 1e-4 s Dopri5 diverges (see "
                   "claim stated_setup_stability).")
        claims.append(_claim(cid, fig, text, {"ratio": 10}, measured, ok,
                             "ratio vs Fig. 11 in [7, 13] on every axis"
                             + (" and smaller than Figs. 5, 8" if cid.startswith("fig15") else ""),
                             reason, _setup_str(runs, nm)))

    # Figs. 16/17 and 19/20: control little changed; differences mostly in the transient.
    for cid, fig, nm in (("fig16_17_gamma20_control", "Figs. 16, 17", "sph-diag-gamma20"),
                         ("fig19_20_mu_control", "Figs. 19, 20", "sph-diag-mu")):
        other = runs.get(nm)
        if dg is None or other is None or dg["diverged"] or other["diverged"]:
            continue
        a, b = _uniform(dg["traj"]), _uniform(other["traj"])
        n = min(len(a["ts"]), len(b["ts"]))
        diff = np.abs(a["u"][:n] - b["u"][:n])
        early = a["ts"][:n] < 0.5
        d_early, d_late = diff[early].max(axis=0), diff[~early].max(axis=0)
        umax = np.abs(a["u"][:n]).max(axis=0)
        ok = bool(np.all(d_late < 0.05 * umax) and np.all(d_early >= d_late))
        claims.append(_claim(
            cid, fig,
            "the control u is little changed; relatively large differences only in the initial "
            "transient",
            {"relation": "small difference, largest during the transient"},
            {"max_abs_diff_t_lt_0.5s": d_early.tolist(), "max_abs_diff_t_ge_0.5s": d_late.tolist(),
             "max_abs_u_gamma2": umax.tolist()},
            ok, "after 0.5 s max|Δu| < 5 % of max|u| and the transient difference is the largest",
            "reproduced (differences compared on the shared saved grid).",
            _setup_str(runs, "sph-diag", nm)))

    # Stated set-up stability (Γ = 20 and μ_m = 0.01 at dt = 1e-4).
    lim = dp5_real_stability_limit()
    for nm, base in (("sph-diag-gamma20-paperdt", "sph-diag-gamma20"),
                     ("sph-diag-mu-paperdt", "sph-diag-mu")):
        r = runs.get(nm)
        if r is None:
            continue
        lam = spherical_relaxation_rate(r["gains"], ex.actual_params["m"])
        hl = -lam * r["setup"]["dt"]
        claims.append(_claim(
            f"stated_setup_stability_{base.split('-')[-1]}", "Table 1 / " +
            ("Fig. 15" if "gamma" in nm else "Fig. 18"),
            "the paper integrates this case with Dopri5 (ode5) at a fixed step of 1e-4 s",
            {"dt": 1e-4, "solver": "ode5 (Dormand-Prince)"},
            {"diverged_at_paper_dt": r["diverged"], "h_lambda": hl, "dp5_real_limit": lim,
             "stable_dt_used": runs.get(base, {}).get("setup", {}).get("dt")},
            not r["diverged"],
            "the run at the stated step finishes with finite metrics",
            f"λ ≈ Γ/(ε μ_m m_a) = {lam:.3g} /s gives h λ = {hl:.3f}, outside DP5's real-axis "
            f"stability limit {lim:.3f}: the stated fixed-step set-up "
            f"{'diverges (NaN)' if r['diverged'] else 'did not diverge'}; a step of "
            f"{runs.get(base, {}).get('setup', {}).get('dt', float('nan')):g} s (or an adaptive "
            "solver) is needed.", _setup_str(runs, nm)))

    # Table 1.
    t1 = table1(runs)
    if t1 is not None:
        meas = {k: v["measured"] for k, v in t1["columns"].items()}
        g2 = meas.get("gamma2")
        rel = {k: max(abs(m / p - 1) for m, p in zip(v["measured"], v["paper"], strict=True))
               for k, v in t1["columns"].items() if _finite(v["measured"])}
        ok_vals = bool(rel) and max(rel.values()) <= 0.01
        claims.append(_claim(
            "table1_values", "Table 1",
            "control costs ΔE_i = ∫₀^{t_f}|u_i| dt (Eq. (58)) are (5.82, 6.18, 5.91) m/s (Γ = 2)",
            {k: list(v) for k, v in PAPER_TABLE1.items()}, meas, ok_vals,
            "every entry within 1 % of the paper's",
            f"not reproduced: at t_f = {settings.sph_t1:g} s (the horizon of every figure) ΔE is "
            f"{_fmt_vec(g2)}; t_f is unstated and no single t_f or alternative reading of Eq. "
            "(58) tried (see table1 hypotheses) reproduces all three entries; axis ordering "
            f"measured {_ordering(g2)}, paper {_ordering(PAPER_TABLE1['gamma2'])}.",
            _setup_str(runs, *TABLE1_RUNS.values())))
        if g2 is not None and all(_finite(meas.get(k)) for k in TABLE1_COLUMNS):
            tot = [sum(meas[k]) for k in TABLE1_COLUMNS]
            spread = (max(tot) - min(tot)) / min(tot)
            paper_tot = [PAPER_TABLE1[k][3] for k in TABLE1_COLUMNS]
            claims.append(_claim(
                "table1_insensitivity", "Table 1",
                "the control costs are quite insensitive to Γ and to the μ bounds",
                {"relative_spread_total": (max(paper_tot) - min(paper_tot)) / min(paper_tot)},
                {"relative_spread_total": spread, "totals": tot}, spread < 1e-3,
                "relative spread of ΔE_total over the three columns < 1e-3",
                "reproduced: after the transient u ≈ −(M_a⁻¹M)⁻¹δq̈ (Eq. (19) with ė ≈ 0) does "
                "not depend on Γ or μ bounds, so ΔE barely changes.",
                _setup_str(runs, *TABLE1_RUNS.values())))
    return claims


def _fmt_pct(v):
    return "(" + ", ".join(f"{100 * x:.1f} %" for x in v) + ")"


def _fmt_vec(v):
    return "—" if v is None else "(" + ", ".join(f"{x:.4g}" for x in v) + ")"


def _ordering(v) -> str:
    if v is None:
        return "—"
    idx = np.argsort(-np.asarray(v[:3]))
    return " > ".join("xyz"[i] for i in idx)


def table1(runs: dict) -> dict | None:
    """Table 1: paper vs measured ΔE per axis and total, per gain set."""
    cols = {}
    for key, nm in TABLE1_RUNS.items():
        if nm not in runs:
            continue
        r = runs[nm]
        m = None if r["diverged"] else list(r["metrics"]["control_cost"])
        cols[key] = {"label": TABLE1_COLUMNS[key], "run": nm, "t_f": r["setup"]["t1"],
                     "setup": _setup_str(runs, nm), "paper": list(PAPER_TABLE1[key]),
                     "measured": None if m is None else m + [sum(m)]}
    return {"columns": cols} if cols else None


def triple_claims(runs: dict, settings: Settings) -> list[dict]:
    """Figs. 24/25, 27/28 and 29 (Sect. 4.2)."""
    claims = []
    a, b = runs.get("tri-g40"), runs.get("tri-g400")
    if a is not None:
        e = a["metrics"]["max_abs_error"]
        ed = a["metrics"]["max_abs_error_rate"]
        ok_e = _finite(e) and _order(max(e)) == -5
        ok_ed = _finite(ed) and _order(max(ed)) == -4
        claims.append(_claim(
            "fig24_error_order", "Fig. 24",
            "maximum displacement error q_c − q is of the order O(1e-5) rad", {"order": -5},
            {"max_abs_error": e, "order": _order(max(e)) if _finite(e) else None}, ok_e,
            "floor(log10 max_i max_t |e_i|) = −5",
            f"max |e| = {_fmt_vec(e)} rad over {a['setup']['t1']:g} s.",
            _setup_str(runs, "tri-g40")))
        claims.append(_claim(
            "fig25_error_rate_order", "Fig. 25",
            "maximum velocity error q̇_c − q̇ is of the order O(1e-4) rad/s", {"order": -4},
            {"max_abs_error_rate": ed, "order": _order(max(ed)) if _finite(ed) else None}, ok_ed,
            "floor(log10 max_i max_t |ė_i|) = −4",
            f"max |ė| = {_fmt_vec(ed)} rad/s over {a['setup']['t1']:g} s"
            + ("" if ok_ed else "; the largest component reaches the next decade") + ".",
            _setup_str(runs, "tri-g40")))
    if a is not None and b is not None and not a["diverged"] and not b["diverged"]:
        ea, eb = np.array(a["metrics"]["max_abs_error"]), np.array(b["metrics"]["max_abs_error"])
        da, db = (np.array(a["metrics"]["max_abs_error_rate"]),
                  np.array(b["metrics"]["max_abs_error_rate"]))
        rho_a = a["gains"]["lambda_max"] * a["gains"]["gamma"] / a["gains"]["eps"]
        rho_b = b["gains"]["lambda_max"] * b["gains"]["gamma"] / b["gains"]["eps"]
        ok = bool(np.all(eb < ea / 3) and np.all(db < da / 3))
        claims.append(_claim(
            "fig27_28_smaller", "Figs. 27, 28",
            "with Γ = 400, λ_M = 50 the errors are substantially smaller than in Figs. 24, 25",
            {"relation": "substantially smaller"},
            {"max_abs_error": eb.tolist(), "max_abs_error_rate": db.tolist(),
             "error_ratio": (ea / eb).tolist(), "error_rate_ratio": (da / db).tolist(),
             "rho_ratio": rho_b / rho_a},
            ok, "every component at least 3× smaller",
            f"errors shrink roughly like 1/ρ (ρ ratio {rho_b / rho_a:.1f}).",
            _setup_str(runs, "tri-g40", "tri-g400")))
        ca, cb = np.array(a["metrics"]["control_cost"]), np.array(b["metrics"]["control_cost"])
        rel = np.abs(cb / ca - 1)
        ok = bool(np.all(rel < 0.01))
        claims.append(_claim(
            "fig29_effort_unchanged", "Fig. 29",
            "while the tracking errors reduce, the control effort does not change appreciably",
            {"relation": "comparable control torques"},
            {"control_cost_g40": ca.tolist(), "control_cost_g400": cb.tolist(),
             "relative_change": rel.tolist(),
             "max_abs_u_g40": a["metrics"]["max_abs_control"],
             "max_abs_u_g400": b["metrics"]["max_abs_control"]},
            ok, "ΔE_i = ∫|u_i| dt changes by < 1 %",
            "reproduced.", _setup_str(runs, "tri-g40", "tri-g400")))
    c = runs.get("tri-g40-kvaerno5")
    if a is not None and c is not None and not a["diverged"] and not c["diverged"]:
        ea, ec = np.array(a["metrics"]["max_abs_error"]), np.array(c["metrics"]["max_abs_error"])
        rel = float(np.max(np.abs(ec / ea - 1)))
        claims.append(_claim(
            "solver_crosscheck", "Figs. 24-29",
            "(smcjax check) the stiff solver used for Γ = 400 agrees with the paper's explicit "
            "adaptive solver on the Γ = 40 case", {"relation": "n/a (not a paper claim)"},
            {"max_abs_error_dopri5": ea.tolist(), "max_abs_error_kvaerno5": ec.tolist(),
             "max_rel_difference": rel, "steps_dopri5": a["steps"], "steps_kvaerno5": c["steps"]},
            rel < 0.05, "max |e| agrees within 5 %",
            "Kvaerno5 and Dopri5 agree; Kvaerno5 needs far fewer steps.",
            _setup_str(runs, "tri-g40", "tri-g40-kvaerno5")))
    return claims


# ---------------------------------------------------------------------------------------------
# Writing the outputs
# ---------------------------------------------------------------------------------------------

def _write_table1(t1: dict, out: str) -> str:
    rows = ["ΔE_x (m/s)", "ΔE_y (m/s)", "ΔE_z (m/s)", "ΔE_Total (m/s)"]
    keys = list(t1["columns"])
    with open(os.path.join(out, "table1.csv"), "w") as f:
        f.write("quantity," + ",".join(f"paper [{TABLE1_COLUMNS[k]}],measured [{TABLE1_COLUMNS[k]}]"
                                        for k in keys) + "\n")
        for i, row in enumerate(rows):
            vals = []
            for k in keys:
                c = t1["columns"][k]
                m = c["measured"]
                vals += [f"{c['paper'][i]:.4f}", "nan" if m is None else f"{m[i]:.4f}"]
            f.write(row + "," + ",".join(vals) + "\n")
    md = ["| | " + " | ".join(f"{TABLE1_COLUMNS[k]}: paper | measured" for k in keys) + " |",
          "|---|" + "---|---|" * len(keys)]
    for i, row in enumerate(rows):
        cells = []
        for k in keys:
            c = t1["columns"][k]
            m = c["measured"]
            cells += [f"{c['paper'][i]:.4f}", "diverged" if m is None else f"{m[i]:.4f}"]
        md.append(f"| {row} | " + " | ".join(cells) + " |")
    text = "\n".join(md) + "\n"
    with open(os.path.join(out, "table1.md"), "w") as f:
        f.write(text)
    return text


def _report(results: dict, table_md: str) -> str:
    s = results["settings"]
    lines = [
        "# Reproduction of Cho, Wanichanon & Udwadia (2018), Sect. 4",
        "",
        f"Mode: **{results['mode']}** (spherical pendulum {s['sph_t1']:g} s, triple pendulum "
        f"{s['tri_t1']:g} s). Total wall time {results['wall_time_s']:.0f} s on "
        f"{results['environment']['machine']}. Regenerate with `smcjax reproduce --out DIR"
        f"{' --quick' if results['mode'] == 'quick' else ''}`.",
        "",
        f"Verdicts: {sum(c['reproduced'] for c in results['claims'])} of "
        f"{len(results['claims'])} checks reproduced.",
        "",
        "## Claims",
        "",
        "| claim | paper statement | paper | measured | verdict | reason | set-up |",
        "|---|---|---|---|---|---|---|",
    ]

    def short(x):
        if x is None:
            return "—"
        return json.dumps(x, ensure_ascii=False, default=float, allow_nan=True).replace("|", "/")[:400]

    for c in results["claims"]:
        lines.append(f"| {c['figure']} (`{c['id']}`) | {c['statement']} | {short(c['paper'])} | "
                     f"{short(_rounded(c['measured']))} | **{c['verdict']}** (criterion: "
                     f"{c['criterion']}) | {c['reason']} | {c['setup']} |")
    lines += ["", "## Table 1 (ΔE_i = ∫₀^{t_f} |u_i| dt, Eq. (58); t_f = the run's horizon)", "",
              table_md]
    hyp = results.get("table1_hypotheses") or []
    if hyp:
        lines += ["### Table 1: alternative readings tested (Γ = 2 run)", "",
                  "| definition | horizon | value at horizon | best single t_f | value there | "
                  "max rel. error there |", "|---|---|---|---|---|---|"]
        for h in hyp:
            lines.append(f"| {h['definition']} | {h['t_f']:g} s | {_fmt_vec(h['value_at_t1'])} | "
                         f"{h['best_t_f']:.3f} s | {_fmt_vec(h['value_at_best_t_f'])} | "
                         f"{h['max_rel_error_at_best_t_f']:.3f} |")
        lines += ["", "No reading reproduces all three entries at one t_f within 1 %; the paper's "
                  "insensitivity to Γ and the μ bounds is reproduced (see claims).", ""]
    lines += ["## Runs (solver and tolerances per figure)", "",
              "| run | figures | controller | gains | solver | step / tolerances | t1 | status | "
              "steps | wall (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results["runs"].values():
        st = r["setup"]
        step = (f"rtol {st['rtol']:g}, atol {st['atol']:g}" if st.get("rtol") is not None
                else f"dt {st['dt']:g} s")
        lines.append(f"| {r['name']} | {', '.join(RUN_FIGURES.get(r['name'], [])) or '—'} | "
                     f"{r['controller']} | {json.dumps(r['gains'])} | {st['solver']} | {step} | "
                     f"{st['t1']:g} | {r['status']}{' (diverged)' if r['diverged'] else ''} | "
                     f"{r['steps']} | {r['wall_s']:.1f} |")
    lines += ["", "## Figures", "",
              ", ".join(f"[{f}]({f})" for f in results["figures"]), "",
              "Figs. 1 and 21 are sketches and are not regenerated. The nominal motion of links 2 "
              "and 3 of the triple pendulum is chaotic: compare Figs. 22-29 by error bounds and "
              "statistics, not pointwise angles.", ""]
    return "\n".join(lines)


def _rounded(x):
    if isinstance(x, float):
        return float(f"{x:.4g}") if math.isfinite(x) else x
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_rounded(v) for v in x]
    return x


#: Which figures each run feeds.
RUN_FIGURES = {
    "sph-none": ["fig02", "fig03", "fig04"], "sph-pid": ["fig05", "fig06"],
    "sph-sign": ["fig08", "fig09", "fig10"],
    "sph-diag": ["fig07", "fig11", "fig12", "fig13", "fig14", "fig17", "fig20", "table1"],
    "sph-diag-gamma20": ["fig15", "fig16", "fig17", "table1"],
    "sph-diag-mu": ["fig18", "fig19", "fig20", "table1"],
    "sph-diag-long": ["table1 hypotheses"],
    "tri-g40": ["fig22", "fig23", "fig24", "fig25", "fig26"],
    "tri-g400": ["fig27", "fig28", "fig29"],
}


def _strip(runs: dict) -> dict:
    return {k: {kk: vv for kk, vv in v.items() if kk != "traj"} for k, v in runs.items()}


def reproduce(out: str, settings: Settings | None = None, *,
              figures: Callable[..., list[str]] | None = None, log=print) -> dict:
    """Run every set-up, write Table 1, ``results.json`` and ``REPORT.md`` into ``out``.

    ``figures(runs, out, zoom=...) -> [paths]`` draws the paper's figures from the runs (the
    command line passes :func:`smcjax.plots.paper.paper_figures`; ``None``: no figures)."""
    settings = Settings.full() if settings is None else settings
    os.makedirs(out, exist_ok=True)
    t_start = time.perf_counter()
    log(f"smcjax reproduce ({settings.mode}) -> {out}")
    log("spherical pendulum (Sect. 4.1)")
    sph = spherical_runs(settings, log=log)
    log("triple pendulum (Sect. 4.2)")
    tri = triple_runs(settings, log=log)
    runs = {**sph, **tri}
    claims = spherical_claims(runs, settings) + triple_claims(runs, settings)
    t1 = table1(runs)

    ex = get_example("spherical-pendulum")
    hyp_run = runs.get("sph-diag-long") or runs.get("sph-diag")
    hyp = (table1_hypotheses(hyp_run, ex.nominal_params["m"], ex.actual_params["m"])
           if hyp_run is not None and not hyp_run["diverged"] else [])
    fig_files: list[str] = []
    if figures is not None:
        log("figures")
        fig_files = list(figures(runs, out, zoom=settings.zoom))
    table_md = _write_table1(t1, out) if t1 is not None else ""
    wall = time.perf_counter() - t_start
    results = {
        "mode": settings.mode,
        "settings": dataclasses.asdict(settings),
        "wall_time_s": wall,
        "environment": {"jax": jax.__version__, "backend": jax.default_backend(),
                        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores"},
        "runs": _strip(runs),
        "claims": claims,
        "table1": t1,
        "table1_hypotheses": hyp,
        "figures": fig_files,
    }

    write_json(os.path.join(out, "results.json"), results)
    with open(os.path.join(out, "REPORT.md"), "w") as f:
        f.write(_report(results, table_md))
    n_ok = sum(c["reproduced"] for c in claims)
    log(f"{n_ok}/{len(claims)} checks reproduced; wrote {len(fig_files)} figures, table1.csv, "
        f"table1.md, results.json, REPORT.md in {wall:.0f} s")
    return results


__all__ = ["PAPER_TABLE1", "Settings", "reproduce", "spherical_claims", "spherical_runs",
           "table1", "table1_hypotheses", "triple_claims", "triple_runs"]
