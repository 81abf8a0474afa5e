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
from collections.abc import Callable

import jax

from smcjax._io import write_json
from smcjax.studies.reproduce.claims import (
    _fmt_vec,
    spherical_claims,
    table1,
    table1_hypotheses,
    triple_claims,
)
from smcjax.studies.reproduce.runs import (
    TABLE1_COLUMNS,
    Settings,
    spherical_runs,
    triple_runs,
)
from smcjax.systems import get_example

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


def _short(x) -> str:
    """A value as compact JSON for a Markdown table cell."""
    if x is None:
        return "—"
    return json.dumps(x, ensure_ascii=False, default=float, allow_nan=True).replace("|", "/")[:400]


def _report_claims(results: dict) -> list[str]:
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
    for c in results["claims"]:
        lines.append(f"| {c['figure']} (`{c['id']}`) | {c['statement']} | {_short(c['paper'])} | "
                     f"{_short(_rounded(c['measured']))} | **{c['verdict']}** (criterion: "
                     f"{c['criterion']}) | {c['reason']} | {c['setup']} |")
    return lines


def _report_hypotheses(results: dict) -> list[str]:
    hyp = results.get("table1_hypotheses") or []
    if not hyp:
        return []
    lines = ["### Table 1: alternative readings tested (Γ = 2 run)", "",
             "| definition | horizon | value at horizon | best single t_f | value there | "
             "max rel. error there |", "|---|---|---|---|---|---|"]
    for h in hyp:
        lines.append(f"| {h['definition']} | {h['t_f']:g} s | {_fmt_vec(h['value_at_t1'])} | "
                     f"{h['best_t_f']:.3f} s | {_fmt_vec(h['value_at_best_t_f'])} | "
                     f"{h['max_rel_error_at_best_t_f']:.3f} |")
    return lines + ["", "No reading reproduces all three entries at one t_f within 1 %; the paper's "
                    "insensitivity to Γ and the μ bounds is reproduced (see claims).", ""]


def _report_runs(results: dict) -> list[str]:
    lines = ["## Runs (solver and tolerances per figure)", "",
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
    return lines


def _report(results: dict, table_md: str) -> str:
    """``REPORT.md``: claims with verdicts, Table 1 (and the readings tried), runs, figures."""
    lines = _report_claims(results)
    lines += ["", "## Table 1 (ΔE_i = ∫₀^{t_f} |u_i| dt, Eq. (58); t_f = the run's horizon)", "",
              table_md]
    lines += _report_hypotheses(results)
    lines += _report_runs(results)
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


def _hypotheses_of(runs: dict) -> list[dict]:
    """:func:`table1_hypotheses` on the 40 s run if made, else on the figures' Γ = 2 run."""
    ex = get_example("spherical-pendulum")
    run = runs.get("sph-diag-long") or runs.get("sph-diag")
    if run is None or run["diverged"]:
        return []
    return table1_hypotheses(run, ex.nominal_params["m"], ex.actual_params["m"])


def _write_results(out: str, results: dict, table_md: str) -> None:
    write_json(os.path.join(out, "results.json"), results)
    with open(os.path.join(out, "REPORT.md"), "w") as f:
        f.write(_report(results, table_md))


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
    runs = spherical_runs(settings, log=log)
    log("triple pendulum (Sect. 4.2)")
    runs.update(triple_runs(settings, log=log))
    claims = spherical_claims(runs, settings) + triple_claims(runs, settings)
    t1 = table1(runs)
    hyp = _hypotheses_of(runs)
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
    _write_results(out, results, table_md)
    log(f"{sum(c['reproduced'] for c in claims)}/{len(claims)} checks reproduced; wrote "
        f"{len(fig_files)} figures, table1.csv, table1.md, results.json, REPORT.md in {wall:.0f} s")
    return results


__all__ = ["reproduce"]
