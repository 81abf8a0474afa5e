"""The figures of Sect. 4 of Cho, Wanichanon & Udwadia (2018), from :mod:`smcjax.studies.reproduce` runs.

Each ``figNN`` function takes the runs dictionary (run name -> dict with a ``traj`` of NumPy
arrays: ts, q, qd, qc, qcd, e, e_dot, u, Qc, Qu, dqdd, residual, residual_actual) and returns the
matplotlib Figure; :func:`paper_figures` writes them all as ``figNN.png``.

Spherical pendulum (Sect. 4.1): e = q_c − q (Eq. (17)) in m, u in m/s² (Eqs. (30), (38), (57)),
Q^c (Eq. (54)) and Q^u = M u in N.  Triple pendulum (Sect. 4.2): e in rad, ė in rad/s, torques
Q^c, Q^u in N·m.
"""

from __future__ import annotations

import os

import matplotlib.pyplot as plt
import numpy as np

DPI = 80
SPH_AXES = ("x", "y", "z")
TRI_AXES = ("θ₁", "θ₂", "θ₃")
TRI_LENGTHS = (1.0, 1.5, 2.0)  # L1, L2, L3 (m), Sect. 4.2
TRI_M1, TRI_G = 1.0, 9.81  # nominal m1 (kg), g (m/s²)


def _traj(runs, name):
    r = runs.get(name)
    if r is None or r.get("traj") is None:
        return None
    return r["traj"]


def components(ts, ys, names, ylabel, title, *, styles=None, labels=None, figsize=(6.4, 5.6)):
    """One panel per coordinate (rows), time on the shared x-axis; ``ys`` is a list of (k, n)."""
    ys = [np.asarray(y) for y in (ys if isinstance(ys, (list, tuple)) else [ys])]
    n = ys[0].shape[1]
    fig, axs = plt.subplots(n, 1, sharex=True, figsize=figsize, squeeze=False)
    styles = styles or ["-"] * len(ys)
    for i in range(n):
        ax = axs[i, 0]
        for j, y in enumerate(ys):
            ax.plot(ts, y[:, i], styles[j], lw=0.9,
                    label=None if labels is None else labels[j])
        ax.set_ylabel(f"{names[i]}: {ylabel}")
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
    if labels is not None:
        axs[0, 0].legend(loc="upper right", fontsize=8)
    axs[-1, 0].set_xlabel("t (s)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def _single(ts, y, ylabel, title, *, label=None, hline=None, hlabel=None):
    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    ax.plot(ts, y, lw=0.9, label=label)
    if hline is not None:
        ax.axhline(hline, color="r", ls="--", lw=0.8, label=hlabel)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    if label or hlabel:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


# ---- Sect. 4.1: spherical pendulum ---------------------------------------------------------

def fig02(runs):
    """Nominal trajectories (controlled by Q^c, Eq. (54)): x-y plane, z(t), 3-D."""
    tr = _traj(runs, "sph-none")
    q, ts = tr["q"], tr["ts"]
    fig = plt.figure(figsize=(9.6, 3.4))
    ax = fig.add_subplot(1, 3, 1)
    ax.plot(q[:, 0], q[:, 1], lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("(a) x-y plane", fontsize=9)
    ax = fig.add_subplot(1, 3, 2)
    ax.plot(ts, q[:, 2], lw=0.8)
    ax.axhline(-np.sqrt(3) / 2 * 3.0, color="r", ls="--", lw=0.8, label="z = −(√3/2)L, Eq. (51b)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("z (m)")
    ax.legend(fontsize=7)
    ax.set_title("(b) z-axis", fontsize=9)
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    ax.plot(q[:, 0], q[:, 1], q[:, 2], lw=0.8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("(c) 3-D", fontsize=9)
    fig.suptitle("Fig. 2  Nominal trajectories", fontsize=10)
    fig.tight_layout()
    return fig


def _residuals(ts, res, title):
    fig, axs = plt.subplots(2, 1, sharex=True, figsize=(6.4, 4.2))
    labels = ("e₁ = x² + y² − L²/4 (m²)", "e₂ = z + (√3/2)L (m)")
    for i in range(2):
        axs[i].plot(ts, res[:, i], lw=0.9)
        axs[i].set_ylabel(labels[i], fontsize=8)
        axs[i].grid(alpha=0.3)
    axs[-1].set_xlabel("t (s)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def fig03(runs):
    tr = _traj(runs, "sph-none")
    return _residuals(tr["ts"], tr["residual"],
                      "Fig. 3  Errors in Eqs. (51a), (51b): nominal system with Q^c (Eq. (54))")


def fig04(runs):
    tr = _traj(runs, "sph-none")
    return _residuals(tr["ts"], tr["residual_actual"],
                      "Fig. 4  Errors in Eqs. (51a), (51b): actual system, u = 0")


def _err(runs, name, title):
    tr = _traj(runs, name)
    return components(tr["ts"], tr["e"], SPH_AXES, "e (m)", title)


def _u(runs, name, title):
    tr = _traj(runs, name)
    return components(tr["ts"], tr["u"], SPH_AXES, "u (m/s²)", title)


def fig05(runs):
    return _err(runs, "sph-pid", "Fig. 5  Tracking errors q_c − q, PID Eq. (57)")


def fig06(runs):
    return _u(runs, "sph-pid", "Fig. 6  Additional control u, PID Eq. (57)")


def fig07(runs):
    """‖δq̈‖∞ of Eq. (55) along the controlled (Eq. (38), Γ = 2) run, with the bound Γ = 2."""
    tr = _traj(runs, "sph-diag")
    dq = np.abs(tr["dqdd"])
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot(tr["ts"], dq.max(axis=1), "k", lw=1.0, label="‖δq̈‖∞")
    for i, c in enumerate(SPH_AXES):
        ax.plot(tr["ts"], dq[:, i], lw=0.6, alpha=0.7, label=f"|δq̈_{c}|")
    ax.axhline(2.0, color="r", ls="--", lw=0.8, label="Γ = 2")
    k = int(np.argmax(dq.max(axis=1)))
    ax.plot(tr["ts"][k], dq[k].max(), "ro", ms=4)
    ax.annotate(f"max {dq[k].max():.3f} ({SPH_AXES[int(np.argmax(dq[k]))]}) at "
                f"t = {tr['ts'][k]:.3f} s", (tr["ts"][k], dq[k].max()), fontsize=8,
                xytext=(10, 5), textcoords="offset points")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("δq̈ (m/s²)")
    ax.set_title("Fig. 7  Infinity norm of Eq. (55) to choose Γ", fontsize=10)
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def fig08(runs):
    return _err(runs, "sph-sign", "Fig. 8  Tracking errors, sign SMC Eq. (30)")


def fig09(runs):
    return _u(runs, "sph-sign", "Fig. 9  Additional control u, sign SMC Eq. (30)")


def _zoom(runs, name, zoom, title):
    tr = _traj(runs, name)
    lo, hi = zoom
    m = (tr["ts"] >= lo - 1e-9) & (tr["ts"] <= hi + 1e-9)
    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    ax.plot(tr["ts"][m], tr["u"][m, 1], ".-", lw=0.8, ms=3)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("u_y (m/s²)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def fig10(runs, zoom=(8.40, 8.41)):
    return _zoom(runs, "sph-sign", zoom,
                 f"Fig. 10  Chattering of sign SMC Eq. (30): u_y, {zoom[0]:g}-{zoom[1]:g} s")


def fig11(runs):
    return _err(runs, "sph-diag", "Fig. 11  Tracking errors, continuous SMC Eq. (38), Γ = 2")


def fig12(runs):
    return _u(runs, "sph-diag", "Fig. 12  Control u, continuous SMC Eq. (38), Γ = 2")


def fig13(runs, zoom=(8.40, 8.41)):
    return _zoom(runs, "sph-diag", zoom,
                 f"Fig. 13  Chattering-free u_y, Eq. (38), {zoom[0]:g}-{zoom[1]:g} s")


def fig14(runs):
    tr = _traj(runs, "sph-diag")
    return components(tr["ts"], [tr["Qu"], tr["Qc"] + tr["Qu"]], SPH_AXES, "force (N)",
                      "Fig. 14  Total control Q^c + Q^u (dashed) and Q^u (solid), Eq. (38)",
                      styles=["-", "--"], labels=["Q^u", "Q^c + Q^u"])


def fig15(runs):
    return _err(runs, "sph-diag-gamma20", "Fig. 15  Tracking errors, Eq. (38), Γ = 20")


def fig16(runs):
    return _u(runs, "sph-diag-gamma20", "Fig. 16  Control u, Eq. (38), Γ = 20")


def _diff(runs, a, b, title):
    ta, tb = _traj(runs, a), _traj(runs, b)
    n = min(len(ta["ts"]), len(tb["ts"]))
    return components(ta["ts"][:n], ta["u"][:n] - tb["u"][:n], SPH_AXES, "Δu (m/s²)", title)


def fig17(runs):
    return _diff(runs, "sph-diag", "sph-diag-gamma20",
                 "Fig. 17  u(Γ = 2) − u(Γ = 20)")


def fig18(runs):
    return _err(runs, "sph-diag-mu", "Fig. 18  Tracking errors, Eq. (38), μ_m = 0.01, μ_M = 3")


def fig19(runs):
    return _u(runs, "sph-diag-mu", "Fig. 19  Control u, Eq. (38), μ_m = 0.01, μ_M = 3")


def fig20(runs):
    return _diff(runs, "sph-diag", "sph-diag-mu",
                 "Fig. 20  u(μ_m = 0.1, μ_M = 0.3) − u(μ_m = 0.01, μ_M = 3)")


# ---- Sect. 4.2: triple pendulum --------------------------------------------------------------

def fig22(runs):
    """Trajectory of mass m3 in the XY-plane over the run (start circle, end square)."""
    tr = _traj(runs, "tri-g40")
    q = tr["q"]
    L = np.array(TRI_LENGTHS)
    x = (L * np.sin(q)).sum(axis=1)
    y = -(L * np.cos(q)).sum(axis=1)
    fig, ax = plt.subplots(figsize=(5.0, 4.6))
    ax.plot(x, y, lw=0.7)
    ax.plot(x[0], y[0], "o", mfc="none", ms=8, label="start")
    ax.plot(x[-1], y[-1], "s", mfc="none", ms=8, label="end")
    ax.set_aspect("equal")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    ax.legend(fontsize=8)
    ax.set_title(f"Fig. 22  Motion of mass m₃, 0-{tr['ts'][-1]:g} s (nominal)", fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def fig23(runs):
    """(a) E₁ (Eq. (62)), (b) Q^c (Eq. (8)/(65)), (c) ‖Q^c‖₂ for the nominal system."""
    tr = _traj(runs, "tri-g40")
    q, qd, ts = tr["q"], tr["qd"], tr["ts"]
    L1 = TRI_LENGTHS[0]
    E1 = TRI_M1 * (0.5 * L1**2 * qd[:, 0] ** 2 - TRI_G * L1 * np.cos(q[:, 0]))
    fig, axs = plt.subplots(3, 1, sharex=True, figsize=(6.4, 6.0))
    axs[0].plot(ts, E1, lw=0.9)
    axs[0].set_ylabel("(a) E₁ (J)")
    for i, c in enumerate(TRI_AXES):
        axs[1].plot(ts, tr["Qc"][:, i], lw=0.9, label=f"Q^c on {c}")
    axs[1].set_ylabel("(b) Q^c (N·m)")
    axs[1].legend(fontsize=7)
    axs[2].plot(ts, np.linalg.norm(tr["Qc"], axis=1), lw=0.9)
    axs[2].set_ylabel("(c) ‖Q^c‖₂ (N·m)")
    axs[2].set_xlabel("t (s)")
    for ax in axs:
        ax.grid(alpha=0.3)
    fig.suptitle("Fig. 23  Energy of m₁ and the control Q^c of the nominal system", fontsize=10)
    fig.tight_layout()
    return fig


def _tri_e(runs, name, title):
    tr = _traj(runs, name)
    return components(tr["ts"], tr["e"], TRI_AXES, "e (rad)", title)


def _tri_ed(runs, name, title):
    tr = _traj(runs, name)
    return components(tr["ts"], tr["e_dot"], TRI_AXES, "ė (rad/s)", title)


def _tri_torques(runs, name, title):
    tr = _traj(runs, name)
    ts, Qu, Qt = tr["ts"], tr["Qu"], tr["Qc"] + tr["Qu"]
    fig, axs = plt.subplots(4, 1, sharex=True, figsize=(6.4, 7.0))
    for i, c in enumerate(TRI_AXES):
        axs[i].plot(ts, Qu[:, i], lw=0.9, label="Q^u = M u")
        axs[i].plot(ts, Qt[:, i], "--", lw=0.9, label="Q^c + Q^u")
        axs[i].set_ylabel(f"({'abc'[i]}) on {c} (N·m)", fontsize=8)
    axs[3].plot(ts, np.linalg.norm(Qu, axis=1), lw=0.9, label="‖Q^u‖₂")
    axs[3].plot(ts, np.linalg.norm(Qt, axis=1), "--", lw=0.9, label="‖Q^c + Q^u‖₂")
    axs[3].set_ylabel("(d) L² norm (N·m)", fontsize=8)
    axs[3].set_xlabel("t (s)")
    axs[0].legend(fontsize=7)
    axs[3].legend(fontsize=7)
    for ax in axs:
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def fig24(runs):
    return _tri_e(runs, "tri-g40", "Fig. 24  Displacement errors q_c − q, Eq. (47), Γ = 40, λ_M = 30")


def fig25(runs):
    return _tri_ed(runs, "tri-g40", "Fig. 25  Velocity errors q̇_c − q̇, Γ = 40, λ_M = 30")


def fig26(runs):
    return _tri_torques(runs, "tri-g40", "Fig. 26  Control torques, Γ = 40, λ_M = 30")


def fig27(runs):
    return _tri_e(runs, "tri-g400", "Fig. 27  Displacement errors, Γ = 400, λ_M = 50")


def fig28(runs):
    return _tri_ed(runs, "tri-g400", "Fig. 28  Velocity errors, Γ = 400, λ_M = 50")


def fig29(runs):
    return _tri_torques(runs, "tri-g400", "Fig. 29  Control torques, Γ = 400, λ_M = 50")


FIGURES = {
    "fig02": fig02, "fig03": fig03, "fig04": fig04, "fig05": fig05, "fig06": fig06,
    "fig07": fig07, "fig08": fig08, "fig09": fig09, "fig10": fig10, "fig11": fig11,
    "fig12": fig12, "fig13": fig13, "fig14": fig14, "fig15": fig15, "fig16": fig16,
    "fig17": fig17, "fig18": fig18, "fig19": fig19, "fig20": fig20, "fig22": fig22,
    "fig23": fig23, "fig24": fig24, "fig25": fig25, "fig26": fig26, "fig27": fig27,
    "fig28": fig28, "fig29": fig29,
}


def paper_figures(runs: dict, out: str, *, zoom=(8.40, 8.41), dpi: int = DPI) -> list[str]:
    """Write every figure as ``out/figNN.png``; returns the file names written."""
    os.makedirs(out, exist_ok=True)
    written = []
    for name, fn in FIGURES.items():
        kwargs = {"zoom": zoom} if name in ("fig10", "fig13") else {}
        fig = fn(runs, **kwargs)
        fname = f"{name}.png"
        fig.savefig(os.path.join(out, fname), dpi=dpi)
        plt.close(fig)
        written.append(fname)
    return written
