"""A compiled single-core peer: the spherical-pendulum closed loop hand-written for numba.

The same closed loop as :func:`smcjax.simulate.simulate` for the paper's Sect. 4.1 example,
written from the paper's hand-derived formulas with scalar arithmetic (no smcjax code):

* nominal and actual accelerations, Eq. (49) / Eq. (56) (M = m I, Eq. (50));
* the reference force Q^c of Eq. (8) in the closed form of Eqs. (53)-(54) (α = 6, β = 5);
* the diagonal continuous SMC, Eqs. (34)-(35) with f(s) = η s (Eq. (37));
* the actual system driven by Q^c + M u, Eq. (16); δq̈ of Eq. (20) / Eq. (55);
* quadratures ∫e, ΔE_i = ∫|u_i| dt (Eq. (58)), ∫e_i² dt, and the running monitors of
  smcjax (max|e|, max|ė|, max|u|, Σ|Δu|, max‖δq̈‖∞) updated after every step;
* Dormand–Prince 5 on diffrax's ConstantStepSize grid (t_k = k h, last step clipped to t₁),
  FSAL: the 7th stage at y_{k+1} gives the next step's first stage and the monitors' signals.

``simulate_many(params, gains, t1, dt)`` loops over the draws serially (one core, no SIMD
across draws: what a C or Fortran user would write).  Returns the metrics as an array
``(N, 22)`` laid out as :data:`METRIC_SLICES`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

L, S_REF, RHO0 = 3.0, 0.01 * math.pi, 1.2754
ALPHA, BETA = 6.0, 5.0
SQRT3 = math.sqrt(3.0)

# Dormand–Prince 5(4), 5th-order solution; row i holds the a_ij of stage i+1 (stage 1 is k1).
DP_A = np.array([
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [1 / 5, 0.0, 0.0, 0.0, 0.0, 0.0],
    [3 / 40, 9 / 40, 0.0, 0.0, 0.0, 0.0],
    [44 / 45, -56 / 15, 32 / 9, 0.0, 0.0, 0.0],
    [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729, 0.0, 0.0],
    [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656, 0.0],
    [35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84],
])

NSTATE = 21  # q, q̇, q_c, q̇_c, ∫e, ΔE, ∫e² (3 each)
#: metric name -> slice of the output row (the keys of smcjax.closedloop.metrics.METRIC_INFO)
METRIC_SLICES = {
    "max_abs_error": slice(0, 3),
    "max_abs_error_rate": slice(3, 6),
    "control_cost": slice(6, 9),
    "max_abs_control": slice(9, 12),
    "total_variation": slice(12, 15),
    "integral_squared_error": slice(15, 18),
    "final_abs_error": slice(18, 21),
    "max_uncertainty_inf_norm": slice(21, 22),
}
NMETRIC = 22


@numba.njit(cache=False, fastmath=False)
def _accel(x, y, z, vx, vy, vz, m, g, cd, out):
    """Eq. (49): a = [0,0,−g] + (g z − |v|²)/|r|² r − ½ C_D (S/m) ρ₀ |v| v."""
    r2 = x * x + y * y + z * z
    v2 = vx * vx + vy * vy + vz * vz
    speed = math.sqrt(v2) if v2 > 0.0 else 0.0
    ten = (g * z - v2) / r2
    dr = -0.5 * cd * S_REF / m * RHO0 * speed
    out[0] = ten * x + dr * vx
    out[1] = ten * y + dr * vy
    out[2] = -g + ten * z + dr * vz


@numba.njit(cache=False, fastmath=False)
def _rhs(s, p, gains, dy, sig, tmp):
    """d/dt of the 21-state closed loop; ``sig`` gets e, ė, u (3 each) and ‖δq̈‖∞."""
    m, g, cd, ma, ga, cda = p[0], p[1], p[2], p[3], p[4], p[5]
    b, k, gamma, eps, mu_m, mu_M, eta = (gains[0], gains[1], gains[2], gains[3], gains[4],
                                         gains[5], gains[6])
    x, y, z, vx, vy, vz = s[0], s[1], s[2], s[3], s[4], s[5]
    a = tmp[0]
    aa = tmp[1]
    qc = tmp[2]
    _accel(x, y, z, vx, vy, vz, m, g, cd, a)
    # Eqs. (53)-(54): Q^c = m [x κ, y κ, b₂ − a_z], κ = (b₁ − 2x a_x − 2y a_y) / (2x² + 2y²)
    b1 = (-2.0 * vx * vx - 2.0 * vy * vy - ALPHA * (2.0 * x * vx + 2.0 * y * vy)
          - BETA * (x * x + y * y - L * L / 4.0))
    b2 = -ALPHA * vz - BETA * (z + SQRT3 / 2.0 * L)
    kap = (b1 - 2.0 * x * a[0] - 2.0 * y * a[1]) / (2.0 * x * x + 2.0 * y * y)
    qc[0] = m * x * kap
    qc[1] = m * y * kap
    qc[2] = m * (b2 - a[2])
    _accel(s[6], s[7], s[8], s[9], s[10], s[11], ma, ga, cda, aa)
    c = gamma / (eps * mu_m)
    dq_inf = 0.0
    for i in range(3):
        e = s[6 + i] - s[i]
        ed = s[9 + i] - s[3 + i]
        w = b * ed + k * e
        sv = ed + b * e + k * s[12 + i]
        D = mu_m if sv * w >= 0.0 else mu_M  # Eq. (35)
        u = -(c * sv + w / D + eta * sv) / m  # Eq. (34), f(s) = η s
        dy[i] = s[3 + i]
        dy[3 + i] = a[i] + qc[i] / m  # Eq. (7)/(13)
        dy[6 + i] = s[9 + i]
        dy[9 + i] = aa[i] + (qc[i] + m * u) / ma  # Eq. (16), Q^u = M u = m u
        dy[12 + i] = e
        dy[15 + i] = abs(u)  # Eq. (58)
        dy[18 + i] = e * e
        sig[i] = e
        sig[3 + i] = ed
        sig[6 + i] = u
        dq = abs((aa[i] - a[i]) + (1.0 / ma - 1.0 / m) * qc[i])  # Eq. (20)/(55)
        if dq > dq_inf:
            dq_inf = dq
    sig[9] = dq_inf


@numba.njit(cache=False, fastmath=False)
def simulate_one(p, gains, t1, dt, n, out):
    """One closed loop from Eq. (52) to t1 with n DP5 steps; writes the 22 metrics to ``out``."""
    s = np.zeros(NSTATE)
    y = np.empty(NSTATE)
    ks = np.empty((7, NSTATE))
    sig = np.empty(10)
    tmp = np.empty((3, 3))
    s[0] = L / math.sqrt(2.0)
    s[1] = L / 2.0
    s[2] = -L / 2.0
    s[3] = -math.sqrt(2.0)
    s[4] = 2.0
    s[5] = 0.0
    for i in range(6):
        s[6 + i] = s[i]
    _rhs(s, p, gains, ks[0], sig, tmp)
    for i in range(3):  # monitors at t0 (total variation starts at 0)
        out[i] = abs(sig[i])
        out[3 + i] = abs(sig[3 + i])
        out[9 + i] = abs(sig[6 + i])
        out[12 + i] = 0.0
    out[21] = sig[9]
    u_prev = np.empty(3)
    for i in range(3):
        u_prev[i] = sig[6 + i]
    for step in range(n):
        tk = step * dt
        tn = t1 if step == n - 1 else (step + 1) * dt
        h = tn - tk
        for st in range(1, 7):
            for j in range(NSTATE):
                acc = 0.0
                for r in range(st):
                    acc += DP_A[st, r] * ks[r, j]
                y[j] = s[j] + h * acc
            _rhs(y, p, gains, ks[st], sig, tmp)
        for j in range(NSTATE):  # FSAL: y_{k+1} is the 7th stage point
            s[j] = y[j]
            ks[0, j] = ks[6, j]
        for i in range(3):
            out[i] = max(out[i], abs(sig[i]))
            out[3 + i] = max(out[3 + i], abs(sig[3 + i]))
            out[9 + i] = max(out[9 + i], abs(sig[6 + i]))
            out[12 + i] += abs(sig[6 + i] - u_prev[i])
            u_prev[i] = sig[6 + i]
        out[21] = max(out[21], sig[9])
    for i in range(3):
        out[6 + i] = s[15 + i]
        out[15 + i] = s[18 + i]
        out[18 + i] = abs(s[6 + i] - s[i])


@numba.njit(cache=False, fastmath=False)
def _simulate_many(params, gains, t1, dt, n):
    out = np.empty((params.shape[0], NMETRIC))
    for i in range(params.shape[0]):
        simulate_one(params[i], gains, t1, dt, n, out[i])
    return out


GAIN_ORDER = ("b", "k", "gamma", "eps", "mu_min", "mu_max", "eta")


def simulate_many(nominal: dict, actual: dict, gains: dict, t1: float, dt: float, n: int):
    """Metrics ``(N, 22)`` of N draws; ``actual`` maps m, g, cd to arrays of length N.

    ``n`` is the number of steps (:func:`smcjax.batch.fixed_step.fixed_grid_steps`).
    """
    N = len(np.atleast_1d(actual["m"]))
    params = np.empty((N, 6))
    params[:, 0], params[:, 1], params[:, 2] = nominal["m"], nominal["g"], nominal["cd"]
    params[:, 3] = actual["m"]
    params[:, 4] = actual["g"]
    params[:, 5] = actual["cd"]
    g = np.array([float(gains[k]) for k in GAIN_ORDER])
    return _simulate_many(params, g, float(t1), float(dt), int(n))


def metrics_dict(rows: np.ndarray) -> dict[str, np.ndarray]:
    """The ``(N, 22)`` array as ``{metric: (N, 3) or (N,)}``."""
    out = {k: rows[:, s] for k, s in METRIC_SLICES.items()}
    out["max_uncertainty_inf_norm"] = out["max_uncertainty_inf_norm"][:, 0]
    return out
