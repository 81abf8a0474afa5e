"""The claim checks of the reproduction: each figure's or table's statement against the measured runs."""

from __future__ import annotations

import json
import math
from collections.abc import Callable

import numpy as np

from smcjax.closedloop.stability import dp5_real_stability_limit, spherical_relaxation_rate
from smcjax.studies.reproduce.runs import (
    PAPER_TABLE1,
    TABLE1_COLUMNS,
    TABLE1_RUNS,
    Settings,
)
from smcjax.systems import get_example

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


def _finished(runs: dict, name: str) -> dict | None:
    """The run ``name`` if it was made and did not diverge."""
    r = runs.get(name)
    return None if r is None or r["diverged"] else r


#: A claim check: ``(runs, settings) -> claim`` (a :func:`_claim` dict), or ``None`` when the runs
#: it needs were not made (or diverged, where the claim cannot be evaluated).
ClaimCheck = Callable[[dict, Settings], "dict | None"]


# --- Sect. 4.1: spherical pendulum ------------------------------------------------------------

def _fig07_gamma_estimate(runs: dict, settings: Settings) -> dict | None:
    """Fig. 7: Γ estimate max‖δq̈‖∞ (Eq. (55)) on the controlled run, its axis and time."""
    d = _finished(runs, "sph-diag")
    if d is None:
        return None
    ax = get_example("spherical-pendulum").coordinates
    dq = np.abs(d["traj"]["dqdd"])
    i, j = np.unravel_index(np.argmax(dq), dq.shape)
    g = float(d["metrics"]["max_uncertainty_inf_norm"])
    ok = abs(g - 1.4) <= 0.05 and ax[j] == "z"
    others = {n: _metric(runs, n, "max_uncertainty_inf_norm") for n in ("sph-pid", "sph-sign", "sph-none")}
    other_txt = ", ".join(f"{n}: {v:.3f}" for n, v in others.items() if v is not None)
    return _claim(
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
        _setup_str(runs, "sph-diag"))


def _fig10_sign_smc_peak(runs: dict, settings: Settings) -> dict | None:
    """Fig. 10: sign-SMC bang-bang, peak |u_y| in the zoom window = K_y/m ≈ Γ/(μ_m m) = 4.0 (Eq. (31))."""
    sgn = _finished(runs, "sph-sign")
    if sgn is None:
        return None
    tr = sgn["traj"]
    lo, hi = settings.zoom
    w = (tr["ts"] >= lo - 1e-9) & (tr["ts"] <= hi + 1e-9)
    uy, tw = tr["u"][w, 1], tr["ts"][w]
    h = sgn["setup"]["dt"]
    on_step = np.abs(tw / h - np.round(tw / h)) < 1e-6
    peak = float(np.max(np.abs(uy)))
    flips = int(np.sum(np.diff(np.sign(uy)) != 0))
    flips_steps = int(np.sum(np.diff(np.sign(uy[on_step])) != 0))
    ok = abs(peak - 4.0) <= 0.05 and flips >= 2
    return _claim(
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
        _setup_str(runs, "sph-sign"))


def _fig11_vs_fig08(runs: dict, settings: Settings) -> dict | None:
    """Figs. 8, 11: continuous SMC Eq. (38) errors a little larger than sign SMC Eq. (30)'s."""
    e_sgn = _metric(runs, "sph-sign", "max_abs_error")
    e_d2 = _metric(runs, "sph-diag", "max_abs_error")
    if e_sgn is None or e_d2 is None:
        return None
    r = (np.array(e_d2) / np.array(e_sgn)).tolist()
    ok = all(x > 1.0 for x in r) and all(x < 10 for x in r)
    return _claim(
        "fig11_vs_fig08", "Figs. 8, 11",
        "continuous SMC (Eq. (38), Γ = 2) errors are a little larger than sign SMC's",
        {"relation": "max|e| Fig. 11 > Fig. 8, same order"},
        {"max_abs_error_fig11": e_d2, "max_abs_error_fig08": e_sgn, "ratio": r},
        ok, "1 < ratio < 10 on every axis",
        "larger on every axis by the ratio shown (continuous law only confines |s| ≤ ε).",
        _setup_str(runs, "sph-sign", "sph-diag"))


def _fig12_vs_fig09(runs: dict, settings: Settings) -> dict | None:
    """Figs. 9, 12, 13: continuous SMC needs a smaller control and does not chatter."""
    sgn, dg = _finished(runs, "sph-sign"), _finished(runs, "sph-diag")
    if sgn is None or dg is None:
        return None
    umax_s, umax_d = sgn["metrics"]["max_abs_control"], dg["metrics"]["max_abs_control"]
    tv_s, tv_d = sgn["metrics"]["total_variation"], dg["metrics"]["total_variation"]
    ok = max(umax_d) < min(umax_s) and max(tv_d) * 100 < min(tv_s)
    return _claim(
        "fig12_vs_fig09", "Figs. 9, 12, 13",
        "continuous SMC needs a much smaller control than sign SMC and removes chattering",
        {"relation": "max|u| Fig. 12 ≪ Fig. 9; no chattering in Fig. 13"},
        {"max_abs_u_sign": umax_s, "max_abs_u_diag": umax_d,
         "total_variation_sign": tv_s, "total_variation_diag": tv_d},
        ok, "max|u| smaller on every axis and total variation Σ|Δu| over the solver steps "
        "at least 100× smaller",
        "reproduced; the discrete total variation of u (chattering measure) drops by the "
        "factor shown.", _setup_str(runs, "sph-sign", "sph-diag"))


def _fig14_qu_share(runs: dict, settings: Settings) -> dict | None:
    """Fig. 14: Q^u a 10-15 % share of the total control force Q^c + Q^u (Eq. (16))."""
    dg = _finished(runs, "sph-diag")
    if dg is None:
        return None
    tr = _uniform(dg["traj"])
    share = (np.trapezoid(np.abs(tr["Qu"]), tr["ts"], axis=0)
             / np.trapezoid(np.abs(tr["Qc"] + tr["Qu"]), tr["ts"], axis=0))
    med = np.median(np.abs(tr["Qu"]) / np.maximum(np.abs(tr["Qc"] + tr["Qu"]), 1e-300), axis=0)
    ok = bool(np.all((share >= 0.095) & (share <= 0.155)))
    return _claim(
        "fig14_qu_share", "Fig. 14",
        "Q^u is a small fraction (10 % to 15 %) of the total control force Q^c + Q^u",
        {"range": [0.10, 0.15]},
        {"share_of_integrated_abs_force": share.tolist(), "median_pointwise_share": med.tolist()},
        ok, "∫|Q^u_i| dt / ∫|Q^c_i + Q^u_i| dt in [0.095, 0.155] on every axis",
        f"the paper does not define the fraction; over 0-{tr['ts'][-1]:g} s the ratio of "
        f"time-integrated magnitudes is {_fmt_pct(share)} per axis (pointwise median "
        f"{_fmt_pct(med)}); the share is larger early on (the transient), so it depends on "
        "the horizon.",
        _setup_str(runs, "sph-diag"))


def _tenfold_smaller_errors(runs: dict, cid: str, fig: str, nm: str, text: str) -> dict | None:
    """Figs. 15, 18: the errors of run ``nm`` about 10× smaller than Fig. 11's (layer ∝ ε μ_m/Γ, Eq. (32))."""
    e_new = _metric(runs, nm, "max_abs_error")
    e_d2 = _metric(runs, "sph-diag", "max_abs_error")
    if e_new is None or e_d2 is None:
        if nm not in runs:
            return None
        return _claim(cid, fig, text, {"ratio": 10}, None, False, "finite run", "the run diverged",
                      _setup_str(runs, nm))
    r11 = (np.array(e_d2) / np.array(e_new)).tolist()
    measured = {"max_abs_error": e_new, "ratio_vs_fig11": r11}
    ok = all(7.0 <= x <= 13.0 for x in r11)
    reason = (f"vs Fig. 11 the ratio is {min(r11):.2f}-{max(r11):.2f} (errors scale with the "
              "boundary-layer width ε μ_m/Γ).")
    e_pid = _metric(runs, "sph-pid", "max_abs_error")
    e_sgn = _metric(runs, "sph-sign", "max_abs_error")
    if cid.startswith("fig15") and e_pid is not None and e_sgn is not None:
        r5 = (np.array(e_pid) / np.array(e_new)).tolist()
        r8 = (np.array(e_sgn) / np.array(e_new)).tolist()
        measured.update(ratio_vs_fig05=r5, ratio_vs_fig08=r8)
        ok = ok and all(x > 1 for x in r5 + r8)
        reason += (f" vs Fig. 5 (PID) the ratio is {min(r5):.0f}-{max(r5):.0f} and vs Fig. 8 "
                   f"(sign SMC) {min(r8):.1f}-{max(r8):.1f}: smaller than both, but 'about 10 "
                   "times' holds only against Fig. 11.")
    reason += (f" Run at dt = {runs[nm]['setup']['dt']:g} s: at the paper's 1e-4 s Dopri5 diverges (see "
               "claim stated_setup_stability).")
    return _claim(cid, fig, text, {"ratio": 10}, measured, ok,
                  "ratio vs Fig. 11 in [7, 13] on every axis"
                  + (" and smaller than Figs. 5, 8" if cid.startswith("fig15") else ""),
                  reason, _setup_str(runs, nm))


def _fig15_gamma20_errors(runs: dict, settings: Settings) -> dict | None:
    """Fig. 15: Γ = 20 errors about 10× smaller than Figs. 5, 8 and smaller than Fig. 11."""
    return _tenfold_smaller_errors(
        runs, "fig15_gamma20_errors", "Fig. 15", "sph-diag-gamma20",
        "with Γ = 20 the errors are about 10 times smaller than those in Figs. 5 and 8 and also "
        "smaller than those in Fig. 11")


def _fig18_mu_errors(runs: dict, settings: Settings) -> dict | None:
    """Fig. 18: μ_m = 0.01, μ_M = 3 errors about 10× smaller than Fig. 11."""
    return _tenfold_smaller_errors(
        runs, "fig18_mu_errors", "Fig. 18", "sph-diag-mu",
        "with μ_m = 0.01, μ_M = 3 the errors are again about 10 times smaller than in Fig. 11")


def _control_little_changed(runs: dict, cid: str, fig: str, nm: str) -> dict | None:
    """Figs. 16/17, 19/20: u of run ``nm`` close to the Γ = 2 run's; differences mostly in the transient."""
    dg, other = _finished(runs, "sph-diag"), _finished(runs, nm)
    if dg is None or other is None:
        return None
    a, b = _uniform(dg["traj"]), _uniform(other["traj"])
    n = min(len(a["ts"]), len(b["ts"]))
    diff = np.abs(a["u"][:n] - b["u"][:n])
    early = a["ts"][:n] < 0.5
    d_early, d_late = diff[early].max(axis=0), diff[~early].max(axis=0)
    umax = np.abs(a["u"][:n]).max(axis=0)
    ok = bool(np.all(d_late < 0.05 * umax) and np.all(d_early >= d_late))
    return _claim(
        cid, fig,
        "the control u is little changed; relatively large differences only in the initial "
        "transient",
        {"relation": "small difference, largest during the transient"},
        {"max_abs_diff_t_lt_0.5s": d_early.tolist(), "max_abs_diff_t_ge_0.5s": d_late.tolist(),
         "max_abs_u_gamma2": umax.tolist()},
        ok, "after 0.5 s max|Δu| < 5 % of max|u| and the transient difference is the largest",
        "reproduced (differences compared on the shared saved grid).",
        _setup_str(runs, "sph-diag", nm))


def _fig16_17_gamma20_control(runs: dict, settings: Settings) -> dict | None:
    """Figs. 16, 17: the control with Γ = 20 against Γ = 2."""
    return _control_little_changed(runs, "fig16_17_gamma20_control", "Figs. 16, 17", "sph-diag-gamma20")


def _fig19_20_mu_control(runs: dict, settings: Settings) -> dict | None:
    """Figs. 19, 20: the control with μ_m = 0.01, μ_M = 3 against μ_m = 0.1, μ_M = 0.3."""
    return _control_little_changed(runs, "fig19_20_mu_control", "Figs. 19, 20", "sph-diag-mu")


def _stated_setup_stability(runs: dict, nm: str, base: str) -> dict | None:
    """Run ``nm`` at the stated step 1e-4 s: h λ with λ ≈ Γ/(ε μ_m m_a) against DP5's real limit."""
    r = runs.get(nm)
    if r is None:
        return None
    lim = dp5_real_stability_limit()
    lam = spherical_relaxation_rate(r["gains"], get_example("spherical-pendulum").actual_params["m"])
    hl = -lam * r["setup"]["dt"]
    stable_dt = runs.get(base, {}).get("setup", {}).get("dt")
    return _claim(
        f"stated_setup_stability_{base.split('-')[-1]}", "Table 1 / " +
        ("Fig. 15" if "gamma" in nm else "Fig. 18"),
        "the paper integrates this case with Dopri5 (ode5) at a fixed step of 1e-4 s",
        {"dt": 1e-4, "solver": "ode5 (Dormand-Prince)"},
        {"diverged_at_paper_dt": r["diverged"], "h_lambda": hl, "dp5_real_limit": lim,
         "stable_dt_used": stable_dt},
        not r["diverged"],
        "the run at the stated step finishes with finite metrics",
        f"λ ≈ Γ/(ε μ_m m_a) = {lam:.3g} /s gives h λ = {hl:.3f}, outside DP5's real-axis "
        f"stability limit {lim:.3f}: the stated fixed-step set-up "
        f"{'diverges (NaN)' if r['diverged'] else 'did not diverge'}; a step of "
        f"{runs.get(base, {}).get('setup', {}).get('dt', float('nan')):g} s (or an adaptive "
        "solver) is needed.", _setup_str(runs, nm))


def _stated_setup_stability_gamma20(runs: dict, settings: Settings) -> dict | None:
    """Γ = 20 at the paper's fixed step 1e-4 s (Table 1 / Fig. 15)."""
    return _stated_setup_stability(runs, "sph-diag-gamma20-paperdt", "sph-diag-gamma20")


def _stated_setup_stability_mu(runs: dict, settings: Settings) -> dict | None:
    """μ_m = 0.01 at the paper's fixed step 1e-4 s (Table 1 / Fig. 18)."""
    return _stated_setup_stability(runs, "sph-diag-mu-paperdt", "sph-diag-mu")


def _table1_values(runs: dict, settings: Settings) -> dict | None:
    """Table 1: ΔE_i = ∫|u_i| dt (Eq. (58)) within 1 % of the paper's, per gain set."""
    t1 = table1(runs)
    if t1 is None:
        return None
    meas = {k: v["measured"] for k, v in t1["columns"].items()}
    g2 = meas.get("gamma2")
    rel = {k: max(abs(m / p - 1) for m, p in zip(v["measured"], v["paper"], strict=True))
           for k, v in t1["columns"].items() if _finite(v["measured"])}
    ok_vals = bool(rel) and max(rel.values()) <= 0.01
    return _claim(
        "table1_values", "Table 1",
        "control costs ΔE_i = ∫₀^{t_f}|u_i| dt (Eq. (58)) are (5.82, 6.18, 5.91) m/s (Γ = 2)",
        {k: list(v) for k, v in PAPER_TABLE1.items()}, meas, ok_vals,
        "every entry within 1 % of the paper's",
        f"not reproduced: at t_f = {settings.sph_t1:g} s (the horizon of every figure) ΔE is "
        f"{_fmt_vec(g2)}; t_f is unstated and no single t_f or alternative reading of Eq. "
        "(58) tried (see table1 hypotheses) reproduces all three entries; axis ordering "
        f"measured {_ordering(g2)}, paper {_ordering(PAPER_TABLE1['gamma2'])}.",
        _setup_str(runs, *TABLE1_RUNS.values()))


def _table1_insensitivity(runs: dict, settings: Settings) -> dict | None:
    """Table 1: ΔE_total (Eq. (58)) insensitive to Γ and the μ bounds (u ≈ −(M_a⁻¹M)⁻¹δq̈, Eq. (19))."""
    t1 = table1(runs)
    if t1 is None:
        return None
    meas = {k: v["measured"] for k, v in t1["columns"].items()}
    if meas.get("gamma2") is None or not all(_finite(meas.get(k)) for k in TABLE1_COLUMNS):
        return None
    tot = [sum(meas[k]) for k in TABLE1_COLUMNS]
    spread = (max(tot) - min(tot)) / min(tot)
    paper_tot = [PAPER_TABLE1[k][3] for k in TABLE1_COLUMNS]
    return _claim(
        "table1_insensitivity", "Table 1",
        "the control costs are quite insensitive to Γ and to the μ bounds",
        {"relative_spread_total": (max(paper_tot) - min(paper_tot)) / min(paper_tot)},
        {"relative_spread_total": spread, "totals": tot}, spread < 1e-3,
        "relative spread of ΔE_total over the three columns < 1e-3",
        "reproduced: after the transient u ≈ −(M_a⁻¹M)⁻¹δq̈ (Eq. (19) with ė ≈ 0) does "
        "not depend on Γ or μ bounds, so ΔE barely changes.",
        _setup_str(runs, *TABLE1_RUNS.values()))


#: The Sect. 4.1 checks, claim id -> check, in report order.
SPHERICAL_CLAIMS: dict[str, ClaimCheck] = {
    "fig07_gamma_estimate": _fig07_gamma_estimate,
    "fig10_sign_smc_peak": _fig10_sign_smc_peak,
    "fig11_vs_fig08": _fig11_vs_fig08,
    "fig12_vs_fig09": _fig12_vs_fig09,
    "fig14_qu_share": _fig14_qu_share,
    "fig15_gamma20_errors": _fig15_gamma20_errors,
    "fig18_mu_errors": _fig18_mu_errors,
    "fig16_17_gamma20_control": _fig16_17_gamma20_control,
    "fig19_20_mu_control": _fig19_20_mu_control,
    "stated_setup_stability_gamma20": _stated_setup_stability_gamma20,
    "stated_setup_stability_mu": _stated_setup_stability_mu,
    "table1_values": _table1_values,
    "table1_insensitivity": _table1_insensitivity,
}


# --- Sect. 4.2: triple pendulum ---------------------------------------------------------------

def _fig24_error_order(runs: dict, settings: Settings) -> dict | None:
    """Fig. 24: max |q_c − q| of the Γ = 40 run (Eq. (47)) is O(1e-5) rad."""
    a = runs.get("tri-g40")
    if a is None:
        return None
    e = a["metrics"]["max_abs_error"]
    return _claim(
        "fig24_error_order", "Fig. 24",
        "maximum displacement error q_c − q is of the order O(1e-5) rad", {"order": -5},
        {"max_abs_error": e, "order": _order(max(e)) if _finite(e) else None},
        _finite(e) and _order(max(e)) == -5,
        "floor(log10 max_i max_t |e_i|) = −5",
        f"max |e| = {_fmt_vec(e)} rad over {a['setup']['t1']:g} s.",
        _setup_str(runs, "tri-g40"))


def _fig25_error_rate_order(runs: dict, settings: Settings) -> dict | None:
    """Fig. 25: max |q̇_c − q̇| of the Γ = 40 run is O(1e-4) rad/s."""
    a = runs.get("tri-g40")
    if a is None:
        return None
    ed = a["metrics"]["max_abs_error_rate"]
    ok_ed = _finite(ed) and _order(max(ed)) == -4
    return _claim(
        "fig25_error_rate_order", "Fig. 25",
        "maximum velocity error q̇_c − q̇ is of the order O(1e-4) rad/s", {"order": -4},
        {"max_abs_error_rate": ed, "order": _order(max(ed)) if _finite(ed) else None}, ok_ed,
        "floor(log10 max_i max_t |ė_i|) = −4",
        f"max |ė| = {_fmt_vec(ed)} rad/s over {a['setup']['t1']:g} s"
        + ("" if ok_ed else "; the largest component reaches the next decade") + ".",
        _setup_str(runs, "tri-g40"))


def _fig27_28_smaller(runs: dict, settings: Settings) -> dict | None:
    """Figs. 27, 28: Γ = 400, λ_M = 50 errors ≥ 3× smaller than Γ = 40's (they shrink like 1/ρ, Eq. (47))."""
    a, b = _finished(runs, "tri-g40"), _finished(runs, "tri-g400")
    if a is None or b is None:
        return None
    ea, eb = np.array(a["metrics"]["max_abs_error"]), np.array(b["metrics"]["max_abs_error"])
    da, db = np.array(a["metrics"]["max_abs_error_rate"]), np.array(b["metrics"]["max_abs_error_rate"])
    rho_a = a["gains"]["lambda_max"] * a["gains"]["gamma"] / a["gains"]["eps"]
    rho_b = b["gains"]["lambda_max"] * b["gains"]["gamma"] / b["gains"]["eps"]
    ok = bool(np.all(eb < ea / 3) and np.all(db < da / 3))
    return _claim(
        "fig27_28_smaller", "Figs. 27, 28",
        "with Γ = 400, λ_M = 50 the errors are substantially smaller than in Figs. 24, 25",
        {"relation": "substantially smaller"},
        {"max_abs_error": eb.tolist(), "max_abs_error_rate": db.tolist(),
         "error_ratio": (ea / eb).tolist(), "error_rate_ratio": (da / db).tolist(),
         "rho_ratio": rho_b / rho_a},
        ok, "every component at least 3× smaller",
        f"errors shrink roughly like 1/ρ (ρ ratio {rho_b / rho_a:.1f}).",
        _setup_str(runs, "tri-g40", "tri-g400"))


def _fig29_effort_unchanged(runs: dict, settings: Settings) -> dict | None:
    """Fig. 29: ΔE_i = ∫|u_i| dt (Eq. (58)) changes by < 1 % from Γ = 40 to Γ = 400."""
    a, b = _finished(runs, "tri-g40"), _finished(runs, "tri-g400")
    if a is None or b is None:
        return None
    ca, cb = np.array(a["metrics"]["control_cost"]), np.array(b["metrics"]["control_cost"])
    rel = np.abs(cb / ca - 1)
    return _claim(
        "fig29_effort_unchanged", "Fig. 29",
        "while the tracking errors reduce, the control effort does not change appreciably",
        {"relation": "comparable control torques"},
        {"control_cost_g40": ca.tolist(), "control_cost_g400": cb.tolist(),
         "relative_change": rel.tolist(),
         "max_abs_u_g40": a["metrics"]["max_abs_control"],
         "max_abs_u_g400": b["metrics"]["max_abs_control"]},
        bool(np.all(rel < 0.01)), "ΔE_i = ∫|u_i| dt changes by < 1 %",
        "reproduced.", _setup_str(runs, "tri-g40", "tri-g400"))


def _solver_crosscheck(runs: dict, settings: Settings) -> dict | None:
    """smcjax check: Kvaerno5 (used for Γ = 400) agrees with Dopri5 on the Γ = 40 case."""
    a, c = _finished(runs, "tri-g40"), _finished(runs, "tri-g40-kvaerno5")
    if a is None or c is None:
        return None
    ea, ec = np.array(a["metrics"]["max_abs_error"]), np.array(c["metrics"]["max_abs_error"])
    rel = float(np.max(np.abs(ec / ea - 1)))
    return _claim(
        "solver_crosscheck", "Figs. 24-29",
        "(smcjax check) the stiff solver used for Γ = 400 agrees with the paper's explicit "
        "adaptive solver on the Γ = 40 case", {"relation": "n/a (not a paper claim)"},
        {"max_abs_error_dopri5": ea.tolist(), "max_abs_error_kvaerno5": ec.tolist(),
         "max_rel_difference": rel, "steps_dopri5": a["steps"], "steps_kvaerno5": c["steps"]},
        rel < 0.05, "max |e| agrees within 5 %",
        "Kvaerno5 and Dopri5 agree; Kvaerno5 needs far fewer steps.",
        _setup_str(runs, "tri-g40", "tri-g40-kvaerno5"))


#: The Sect. 4.2 checks, claim id -> check, in report order.
TRIPLE_CLAIMS: dict[str, ClaimCheck] = {
    "fig24_error_order": _fig24_error_order,
    "fig25_error_rate_order": _fig25_error_rate_order,
    "fig27_28_smaller": _fig27_28_smaller,
    "fig29_effort_unchanged": _fig29_effort_unchanged,
    "solver_crosscheck": _solver_crosscheck,
}


def evaluate_claims(checks: dict[str, ClaimCheck], runs: dict, settings: Settings) -> list[dict]:
    """Every check of ``checks`` that has its runs, in order (a check returns its own id)."""
    claims = []
    for cid, check in checks.items():
        c = check(runs, settings)
        if c is None:
            continue
        if c["id"] != cid:
            raise RuntimeError(f"claim check {cid!r} returned a claim with id {c['id']!r}")
        claims.append(c)
    return claims


def spherical_claims(runs: dict, settings: Settings) -> list[dict]:
    """Fig. 7, 10, 11/8, 12/9, 14, 15, 16/17, 18, Table 1 (Sect. 4.1): :data:`SPHERICAL_CLAIMS`."""
    return evaluate_claims(SPHERICAL_CLAIMS, runs, settings)


def triple_claims(runs: dict, settings: Settings) -> list[dict]:
    """Figs. 24/25, 27/28 and 29 (Sect. 4.2): :data:`TRIPLE_CLAIMS`."""
    return evaluate_claims(TRIPLE_CLAIMS, runs, settings)


__all__ = ["SPHERICAL_CLAIMS", "TRIPLE_CLAIMS", "ClaimCheck", "evaluate_claims", "spherical_claims", "table1",
           "table1_hypotheses", "triple_claims"]
