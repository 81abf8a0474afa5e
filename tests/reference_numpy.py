"""An independent, plain-NumPy implementation of the spherical-pendulum closed loop (Sect. 4.1).

Written from the paper's hand-derived formulas (Eqs. (49), (53), (54), (16), (30)-(31), (34)-(35),
(57)) with its own Dormand–Prince 5(4) fixed step, sharing no code with smcjax.  Used by
``tests/test_independent.py`` to check :func:`smcjax.simulate`.
"""

import numpy as np

L, S_REF, RHO0 = 3.0, 0.01 * np.pi, 1.2754
ALPHA, BETA = 6.0, 5.0

# Dormand–Prince 5(4) tableau (Dormand & Prince 1980), 5th-order weights.
C = np.array([0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1, 1])
A = [
    [],
    [1 / 5],
    [3 / 40, 9 / 40],
    [44 / 45, -56 / 15, 32 / 9],
    [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729],
    [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656],
    [35 / 384, 0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84],
]
B = np.array([35 / 384, 0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0])


def accel(r, v, m, g, cd):
    """Eq. (49)/(56)."""
    return (np.array([0.0, 0.0, -g]) + (g * r[2] - v @ v) / (r @ r) * r
            - 0.5 * cd * S_REF / m * RHO0 * np.sqrt(v @ v) * v)


def qc_force(r, v, a, m):
    """Eqs. (53)-(54)."""
    x, y, z = r
    xd, yd, zd = v
    b1 = -2 * xd**2 - 2 * yd**2 - ALPHA * (2 * x * xd + 2 * y * yd) - BETA * (x**2 + y**2 - L**2 / 4)
    b2 = -ALPHA * zd - BETA * (z + np.sqrt(3) / 2 * L)
    k = (b1 - 2 * x * a[0] - 2 * y * a[1]) / (2 * x**2 + 2 * y**2)
    return m * np.array([x * k, y * k, b2 - a[2]])


def control(name, gains, e, ed, ei, m):
    b, k = gains.get("b"), gains.get("k")
    if name == "pid":  # Eq. (57)
        return gains["kp"] * e + gains["ki"] * ei + gains["kd"] * ed
    w = b * ed + k * e
    sv = ed + b * e + k * ei
    mu_m, mu_M, G = gains["mu_min"], gains["mu_max"], gains["gamma"]
    if name == "sign-smc":  # Eqs. (30)-(31)
        K = (G + (1 - np.sqrt(mu_m / mu_M)) * np.abs(w)) / mu_m
        return -(w / np.sqrt(mu_m * mu_M) + K * np.sign(sv)) / m
    if name == "diag-smc":  # Eqs. (34)-(35), (37)
        D = np.where(sv * w >= 0, mu_m, mu_M)
        return -(G / (gains["eps"] * mu_m) * sv + w / D + gains["eta"] * sv) / m
    raise ValueError(name)


def signals(y, nom, act, name, gains):
    q, qd, qc, qcd, ei = y[0:3], y[3:6], y[6:9], y[9:12], y[12:15]
    a = accel(q, qd, *nom)
    Qc = qc_force(q, qd, a, nom[0])
    e, ed = qc - q, qcd - qd
    u = control(name, gains, e, ed, ei, nom[0])
    aa = accel(qc, qcd, *act)
    qcdd = aa + (Qc + nom[0] * u) / act[0]  # Eq. (16) with M = m I
    dqdd = (aa - a) + (1 / act[0] - 1 / nom[0]) * Qc  # Eq. (55)
    qdd = a + Qc / nom[0]
    return qdd, qcdd, e, ed, u, dqdd


def rhs(y, nom, act, name, gains):
    qdd, qcdd, e, ed, u, _ = signals(y, nom, act, name, gains)
    return np.concatenate([y[3:6], qdd, y[9:12], qcdd, e, np.abs(u), e**2])


def run(name, gains, t1=1.0, h=1e-4, nom=(5.0, 9.0, 0.6), act=(6.0, 9.81, 0.47)):
    """Fixed-step DP5 from Eq. (52); returns the same metrics as smcjax's ``Metrics``."""
    q0 = np.array([L / np.sqrt(2), L / 2, -L / 2])
    qd0 = np.array([-np.sqrt(2), 2.0, 0.0])
    y = np.concatenate([q0, qd0, q0, qd0, np.zeros(9)])
    _, _, e, ed, u, dq = signals(y, nom, act, name, gains)
    max_e, max_ed, max_u = np.abs(e), np.abs(ed), np.abs(u)
    tv, u_prev, max_dq = np.zeros(3), u, np.max(np.abs(dq))
    steps = int(round(t1 / h))
    for _ in range(steps):
        ks = []
        for i in range(7):
            yi = y + h * sum(A[i][j] * ks[j] for j in range(i)) if i else y
            ks.append(rhs(yi, nom, act, name, gains))
        y = y + h * sum(B[i] * ks[i] for i in range(7))
        _, _, e, ed, u, dq = signals(y, nom, act, name, gains)
        max_e, max_ed = np.maximum(max_e, np.abs(e)), np.maximum(max_ed, np.abs(ed))
        max_u = np.maximum(max_u, np.abs(u))
        tv += np.abs(u - u_prev)
        u_prev = u
        max_dq = max(max_dq, np.max(np.abs(dq)))
    q, qd = y[0:3], y[3:6]
    return {
        "max_abs_error": max_e,
        "max_abs_error_rate": max_ed,
        "control_cost": y[15:18],
        "max_abs_control": max_u,
        "total_variation": tv,
        "integral_squared_error": y[18:21],
        "final_abs_error": np.abs(y[6:9] - q),
        "max_uncertainty_inf_norm": max_dq,
        "final_constraint_residual": np.array([q[0] ** 2 + q[1] ** 2 - L**2 / 4, q[2] + np.sqrt(3) / 2 * L]),
        "_qd": qd,
    }
