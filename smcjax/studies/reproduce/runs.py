"""The paper's Sect. 4 runs: its numbers (kept apart from everything measured), the settings and run specifications."""

from __future__ import annotations

import dataclasses
import math
import numbers
import time
import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from smcjax.closedloop.settings import SOLVERS, SolverSettings
from smcjax.closedloop.simulate import simulate
from smcjax.closedloop.stability import StepStabilityWarning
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
                     "tri_rtol", "tri_atol", "tri_save_dt", "sph_long_t1", "tri_dp5_probe_t1"):
            value = getattr(self, name)
            if value is None and name in ("sph_long_t1", "tri_dp5_probe_t1"):
                continue  # these two runs are optional
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
                raise ConfigError(f"Settings.{name} must be finite and > 0, got {value!r}")
        lo, hi = self.zoom
        if not 0 <= lo < hi <= self.sph_t1:
            raise ConfigError(f"Settings.zoom must satisfy 0 <= start < end <= sph_t1 = "
                              f"{self.sph_t1}, got {self.zoom}")

    def spherical_setup(self, *, dt: float | None = None, t1: float | None = None) -> SolverSettings:
        """Fixed-step Dormand-Prince 5 (Sect. 4.1): ``dt`` default ``sph_dt``, ``t1`` default ``sph_t1``."""
        return SolverSettings(t1=self.sph_t1 if t1 is None else t1, dt=self.sph_dt if dt is None else dt,
                              solver="dopri5")

    def triple_setup(self, *, solver: str = "dopri5", t1: float | None = None) -> SolverSettings:
        """Adaptive ``solver`` at ``tri_rtol``/``tri_atol`` (Sect. 4.2), ``t1`` default ``tri_t1``."""
        return SolverSettings(t1=self.tri_t1 if t1 is None else t1, rtol=self.tri_rtol,
                              atol=self.tri_atol, solver=solver)


# ---------------------------------------------------------------------------------------------
# Running the paper's set-ups
# ---------------------------------------------------------------------------------------------

class RunSpec(NamedTuple):
    """One run of the reproduction: controller and gains, integrator set-up, saved times."""
    name: str
    controller: str
    gains: dict
    setup: SolverSettings
    save_ts: np.ndarray | None


def _grid(t1: float, step: float, extra: np.ndarray | None = None) -> np.ndarray:
    ts = np.round(np.arange(0.0, t1 + 0.5 * step, step), 10)
    ts = ts[ts <= t1]
    if extra is not None:
        ts = np.unique(np.concatenate([ts, extra]))
    return ts


def _to_numpy(traj) -> dict[str, np.ndarray]:
    return {f.name: np.asarray(getattr(traj, f.name)) for f in dataclasses.fields(traj)}


def setup_record(setup: SolverSettings) -> dict:
    """A run's set-up as written to ``results.json``: solver (diffrax class name), dt, [rtol, atol], t1."""
    rec: dict = {"solver": SOLVERS[setup.solver], "dt": setup.dt}
    if setup.adaptive:
        rec.update(rtol=setup.rtol, atol=setup.atol)
    rec["t1"] = setup.t1
    return rec


def _simulate_recording_guard(problem, controller, kw):
    """``simulate`` with the step-stability guard's warning recorded instead of printed.

    The stated-set-up runs (Γ = 20 / μ_m = 0.01 at h = 1e-4) are *meant* to be unstable; every
    other warning is passed on.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", StepStabilityWarning)
        res = jax.block_until_ready(simulate(problem, controller, **kw))
    for w in caught:
        if not issubclass(w.category, StepStabilityWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return res, [str(w.message) for w in caught if issubclass(w.category, StepStabilityWarning)]


def _run(spec: RunSpec, system: str, problem, *, make) -> dict:
    """One closed-loop run (Eqs. (13), (16)): metrics, saved signals, solver statistics."""
    kw = spec.setup.simulate_kwargs()
    if spec.save_ts is not None:
        kw["save_ts"] = jnp.asarray(spec.save_ts)
    t0 = time.perf_counter()
    res, stability_warnings = _simulate_recording_guard(problem, make(spec.controller, spec.gains), kw)
    wall = time.perf_counter() - t0
    return {
        "stability_warnings": stability_warnings,
        "name": spec.name, "system": system, "controller": spec.controller, "gains": dict(spec.gains),
        "setup": setup_record(spec.setup), "metrics": res.metrics.to_dict(), "status": res.status_name(),
        "diverged": bool(res.diverged), "steps": int(res.num_steps),
        "rejected_steps": int(res.num_rejected_steps), "wall_s": round(wall, 3),
        "traj": None if res.trajectory is None else _to_numpy(res.trajectory),
    }


def _run_all(specs: list[RunSpec], system: str, *, make: Callable | None, only, log,
             label: Callable[[RunSpec], str]) -> dict[str, dict]:
    """Run ``specs`` (those named in ``only``, when given) in order, one log line each."""
    make = make_controller if make is None else make
    problem = get_example(system).problem()
    runs = {}
    for spec in specs:
        if only is not None and spec.name not in only:
            continue
        runs[spec.name] = r = _run(spec, system, problem, make=make)
        log(f"  {spec.name:<26} {label(spec):<9} {r['status']:<10} steps={r['steps']:>7}  "
            f"{r['wall_s']:6.1f} s{'  DIVERGED' if r['diverged'] else ''}")
    return runs


def spherical_specs(settings: Settings) -> list[RunSpec]:
    """The Sect. 4.1 runs, saved on one grid (uniform plus the zoom window of Figs. 10, 13)."""
    s = settings
    ex = get_example("spherical-pendulum")
    zoom = np.round(s.zoom[0] + s.zoom_dt * np.arange(round((s.zoom[1] - s.zoom[0]) / s.zoom_dt) + 1), 10)
    ts = _grid(s.sph_t1, s.sph_save_dt, zoom)
    paper, stiff = s.spherical_setup(), s.spherical_setup(dt=s.sph_stiff_dt)
    diag = ex.gains["diag-smc"]
    gamma20, mu_wide = {**diag, "gamma": 20.0}, {**diag, "mu_min": 0.01, "mu_max": 3.0}
    specs = [
        RunSpec("sph-none", "none", {}, paper, ts),
        RunSpec("sph-pid", "pid", ex.gains["pid"], paper, ts),
        RunSpec("sph-sign", "sign-smc", ex.gains["sign-smc"], paper, ts),
        RunSpec("sph-diag", "diag-smc", diag, paper, ts),
        # saved on the same grid only so that they share the compiled solve of "sph-diag"
        RunSpec("sph-diag-gamma20-paperdt", "diag-smc", gamma20, paper, ts),
        RunSpec("sph-diag-mu-paperdt", "diag-smc", mu_wide, paper, ts),
        RunSpec("sph-diag-gamma20", "diag-smc", gamma20, stiff, ts),
        RunSpec("sph-diag-mu", "diag-smc", mu_wide, stiff, ts),
    ]
    if s.sph_long_t1 is not None:
        long_ts = ts if s.sph_long_t1 == s.sph_t1 else _grid(s.sph_long_t1, 2e-3)
        specs.append(RunSpec("sph-diag-long", "diag-smc", diag, s.spherical_setup(t1=s.sph_long_t1), long_ts))
    return specs


def spherical_runs(settings: Settings, make: Callable | None = None,
                   only: tuple[str, ...] | None = None, log=print) -> dict[str, dict]:
    """The Sect. 4.1 runs: u = 0 (Fig. 4), PID Eq. (57), sign SMC Eq. (30), diagonal SMC Eq. (38)
    with the three gain sets of Table 1 (and the latter two at the paper's step, to record that
    they diverge there)."""
    return _run_all(spherical_specs(settings), "spherical-pendulum", make=make, only=only, log=log,
                    label=lambda spec: spec.controller)


def triple_specs(settings: Settings) -> list[RunSpec]:
    """The Sect. 4.2 runs: Dopri5 for Γ = 40, Kvaerno5 for Γ = 400 and for the cross-check."""
    s = settings
    ts = _grid(s.tri_t1, s.tri_save_dt)
    g40 = get_example("triple-pendulum").gains["matrix-smc"]
    g400 = {**g40, "gamma": 400.0, "lambda_max": 50.0}
    dp5, kv5 = s.triple_setup(), s.triple_setup(solver="kvaerno5")
    specs = [
        RunSpec("tri-g40", "matrix-smc", g40, dp5, ts),
        RunSpec("tri-g400", "matrix-smc", g400, kv5, ts),
        RunSpec("tri-g40-kvaerno5", "matrix-smc", g40, kv5, ts),  # shares tri-g400's compile
    ]
    if s.tri_dp5_probe_t1 is not None:
        specs.append(RunSpec("tri-g400-dopri5-probe", "matrix-smc", g400,
                             s.triple_setup(t1=s.tri_dp5_probe_t1), None))
    return specs


def triple_runs(settings: Settings, make: Callable | None = None,
                only: tuple[str, ...] | None = None, log=print) -> dict[str, dict]:
    """The Sect. 4.2 runs: matrix SMC Eq. (47) with Γ = 40, λ_M = 30 (Figs. 24-26) and Γ = 400,
    λ_M = 50 (Figs. 27-29), plus a solver cross-check."""
    return _run_all(triple_specs(settings), "triple-pendulum", make=make, only=only, log=log,
                    label=lambda spec: SOLVERS[spec.setup.solver])


__all__ = ["PAPER_TABLE1", "TABLE1_COLUMNS", "TABLE1_RUNS", "RunSpec", "Settings", "setup_record",
           "spherical_runs", "spherical_specs", "triple_runs", "triple_specs"]
