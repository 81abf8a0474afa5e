"""An independent plain-NumPy sampled-data loop of the spherical pendulum (issue 21's semantics).

Written from the issue's contract and the paper's formulas, sharing no code with smcjax (it reuses
only the hand-derived dynamics, Q^c and control laws of ``tests/reference_numpy.py``: Eqs. (49),
(53)-(54), (30)-(31), (34)-(35), (57)).  Per sample k: e_k = q_c − q, ė_k, I_k = Ts Σ_{j<k} e_j,
u_k by the law, F_k = Q^c(t_k) + m u_k (Eq. (16), M = m I), optional clip to ±F_max, a delay of
``delay_samples`` whole periods (F_{-j} = Q^c(t0)), zero-order hold; between samples DP5 with
``n_sub`` sub-steps per period on (q, q̇, q_c, q̇_c, ∫e²).  ``noise(k)`` may add (δq, δq̇) to the
measurement.  Used by ``tests/test_sampled.py``.
"""

import numpy as np

from tests.reference_numpy import A, B, L, accel, control, qc_force


def _held_rhs(y, F, nom, act):
    q, qd, qc, qcd = y[0:3], y[3:6], y[6:9], y[9:12]
    a = accel(q, qd, *nom)
    Qc = qc_force(q, qd, a, nom[0])
    qdd = a + Qc / nom[0]
    aa = accel(qc, qcd, *act)
    qcdd = aa + F / act[0]
    dq = (aa - a) + (1 / act[0] - 1 / nom[0]) * Qc
    e = qc - q
    return np.concatenate([qd, qdd, qcd, qcdd, e**2]), (np.abs(e), np.abs(qcd - qd), np.max(np.abs(dq)))


def run_sampled(name, gains, *, Ts, t1, n_sub, nom=(5.0, 9.0, 0.6), act=(6.0, 9.81, 0.47), force_limit=None,
                delay_samples=0, noise=None):
    """Metrics of the sampled loop (as smcjax's ``Metrics``) plus ``saturation_fraction``."""
    q0 = np.array([L / np.sqrt(2), L / 2, -L / 2])
    qd0 = np.array([-np.sqrt(2), 2.0, 0.0])
    y = np.concatenate([q0, qd0, q0, qd0, np.zeros(3)])
    K = int(round(t1 / Ts))
    h = Ts / n_sub
    a0 = accel(q0, qd0, *nom)
    history = [qc_force(q0, qd0, a0, nom[0])] * (delay_samples + 1)  # F_{-1}, ... = Q^c(t0)
    _, (max_e, max_ed, max_dq) = _held_rhs(y, history[0], nom, act)
    I = np.zeros(3)
    cost, max_u, tv, u_prev = np.zeros(3), np.zeros(3), np.zeros(3), None
    sat_count = np.zeros(3)
    for k in range(K):
        q, qd, qc, qcd = y[0:3], y[3:6], y[6:9], y[9:12]
        dq_, dqd_ = noise(k) if noise is not None else (0.0, 0.0)
        e, ed = (qc + dq_) - q, (qcd + dqd_) - qd
        u = control(name, gains, e, ed, I, nom[0])
        a = accel(q, qd, *nom)
        F_cmd = qc_force(q, qd, a, nom[0]) + nom[0] * u
        F = F_cmd if force_limit is None else np.clip(F_cmd, -force_limit, force_limit)
        sat_count += F != F_cmd
        I = I + Ts * e  # anti_windup="none"
        cost += Ts * np.abs(u)
        max_u = np.maximum(max_u, np.abs(u))
        if u_prev is not None:
            tv += np.abs(u - u_prev)
        u_prev = u
        history = [F] + history[:-1]
        F_applied = history[delay_samples]
        for _ in range(n_sub):
            ks = []
            for i in range(7):
                yi = y + h * sum(A[i][j] * ks[j] for j in range(i)) if i else y
                ki, obs = _held_rhs(yi, F_applied, nom, act)
                ks.append(ki)
            y = y + h * sum(B[i] * ks[i] for i in range(7))
            _, (ae, aed, adq) = _held_rhs(y, F_applied, nom, act)
            max_e, max_ed, max_dq = np.maximum(max_e, ae), np.maximum(max_ed, aed), max(max_dq, adq)
    q = y[0:3]
    return {
        "max_abs_error": max_e,
        "max_abs_error_rate": max_ed,
        "control_cost": cost,
        "max_abs_control": max_u,
        "total_variation": tv,
        "integral_squared_error": y[12:15],
        "final_abs_error": np.abs(y[6:9] - q),
        "max_uncertainty_inf_norm": max_dq,
        "final_constraint_residual": np.array([q[0] ** 2 + q[1] ** 2 - L**2 / 4, q[2] + np.sqrt(3) / 2 * L]),
        "saturation_fraction": sat_count / K,
    }
