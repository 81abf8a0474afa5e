# ruff: noqa: E501  (notebook cell sources may be longer than library lines)
"""Generate the tutorial notebooks (``python notebooks/_build.py``); edit here, not in the .ipynb.

The notebooks are committed without outputs.  Each reads ``SMCJAX_NB_SCALE`` in its first code
cell: ``full`` (default) runs the paper's horizons, ``small`` the short runs the test suite
executes (``tests/test_notebooks.py``).  Cell ids are fixed so regenerating is deterministic.
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent


def _src(text: str) -> str:
    return textwrap.dedent(text).strip("\n")


def md(text):
    return ("markdown", _src(text))


def code(text):
    return ("code", _src(text))


def _scale(small: str, full: str):
    """The parameter cell every notebook starts with: ``NAME = small if SMALL else full``."""
    lines = [
        "import os",
        "",
        '# "full": the paper\'s horizons (default).  "small": short runs, used by the test suite.',
        'SCALE = os.environ.get("SMCJAX_NB_SCALE", "full")',
        'if SCALE not in ("small", "full"):',
        '    raise ValueError(f"SMCJAX_NB_SCALE must be \'small\' or \'full\', got {SCALE!r}")',
        'SMALL = SCALE == "small"',
    ]
    for s, f in zip(_src(small).splitlines(), _src(full).splitlines(), strict=True):
        name_s, val_s = (x.strip() for x in s.split("=", 1))
        name_f, val_f = (x.strip() for x in f.split("=", 1))
        assert name_s == name_f, (name_s, name_f)
        lines.append(f"{name_s} = {val_s} if SMALL else {val_f}")
    return ("code", "\n".join(lines))


IMPORTS = code(
    """
    import jax

    jax.config.update("jax_enable_x64", True)  # smcjax never flips this for you

    import jax.numpy as jnp
    import matplotlib.pyplot as plt
    import numpy as np

    import smcjax
    """
)

# --------------------------------------------------------------------------------------------
# 01: quickstart, the spherical pendulum of Sect. 4.1
# --------------------------------------------------------------------------------------------

QUICKSTART = [
    md(
        """
        # Quickstart: the spherical pendulum of Cho, Wanichanon & Udwadia (2018), Sect. 4.1

        A bob on a 3 m rod with air drag must move on a horizontal circle (Eq. (51)).  We

        1. build the **nominal** model (Eqs. (49)–(50)) and the **actual**, uncertain pendulum,
        2. write the two requirements as a constraint φ(q, t) = 0, stabilised by Eq. (10),
        3. get the FECM reference force Q^c (Eq. (8)) — `smcjax` differentiates φ for you,
        4. add the continuous sliding-mode compensator u (Eq. (38)) and simulate nominal and actual
           systems together,
        5. compare with the paper's PID (Eq. (57)) and the conventional sign SMC (Eq. (30)).

        `SCALE = "full"` reproduces the paper's 10 s runs; the test suite runs a 2 s horizon.
        """
    ),
    _scale(
        """
        T1 = 2.0
        """,
        """
        T1 = 10.0
        """,
    ),
    IMPORTS,
    md(
        """
        ## 1. Nominal model and actual system

        `SphericalPendulum` is Eq. (49) in Cartesian coordinates q = (x, y, z); its mass matrix is
        M = m I (Eq. (50)).  The nominal parameters are what the designer believes; the actual
        pendulum has m_a = 6 kg, g_a = 9.81 m/s², C_D,a = 0.47 (Sect. 4.1).
        """
    ),
    code(
        """
        from smcjax.systems import CircularOrbit, SphericalPendulum

        L = 3.0
        nominal = SphericalPendulum(m=5.0, g=9.0, cd=0.6, length=L)
        actual = SphericalPendulum(m=6.0, g=9.81, cd=0.47, length=L)

        q0 = jnp.array([L / np.sqrt(2), L / 2, -L / 2])  # Eq. (52): not on the orbit
        qd0 = jnp.array([-np.sqrt(2), 2.0, 0.0])
        print("M(q0) =\\n", nominal.mass_matrix(q0, 0.0))
        """
    ),
    md(
        """
        ## 2. The requirements as a constraint

        Eq. (51): x² + y² = L²/4 and z = −(√3/2) L.  `CircularOrbit` is just the function
        φ(q, t) = (x² + y² − L²/4, z + (√3/2) L); `HolonomicConstraint` stabilises it with
        φ̈ + α φ̇ + β φ = 0 (Eq. (10), the paper's α = 6, β = 5) and returns A, b of Eq. (12a) by
        automatic differentiation.  We check them against the paper's hand derivation, Eq. (53).
        """
    ),
    code(
        """
        alpha, beta = 6.0, 5.0
        orbit = smcjax.HolonomicConstraint(phi=CircularOrbit(length=L), alpha=alpha, beta=beta)
        A, b = orbit.matrices(q0, qd0, 0.0)
        print("A =\\n", A, "\\nb =", b)

        # Eq. (53), derived by hand in the paper -- only as a check, smcjax never needs it.
        x, y, z = q0
        xd, yd, zd = qd0
        A_53 = jnp.array([[2 * x, 2 * y, 0.0], [0.0, 0.0, 1.0]])
        b_53 = jnp.array([
            -2 * xd**2 - 2 * yd**2 - alpha * (2 * x * xd + 2 * y * yd) - beta * (x**2 + y**2 - L**2 / 4),
            -alpha * zd - beta * (z + np.sqrt(3) / 2 * L),
        ])
        np.testing.assert_allclose(A, A_53, rtol=1e-12)
        np.testing.assert_allclose(b, b_53, rtol=1e-12)
        """
    ),
    md(
        """
        ## 3. The FECM reference force Q^c (Eq. (8))

        Q^c = Aᵀ(A M⁻¹ Aᵀ)⁺(b − A a) makes the *nominal* pendulum satisfy the stabilised
        constraints exactly.  For this system the paper writes it out as Eq. (54); again a check.
        """
    ),
    code(
        """
        Qc = smcjax.reference_control_force(nominal, orbit, q0, qd0, 0.0)
        ax_, ay_, az_ = nominal.acceleration(q0, qd0, 0.0)
        b1, b2 = b_53
        Q_54 = nominal.m * jnp.array([
            x / (2 * x**2 + 2 * y**2) * (b1 - 2 * x * ax_ - 2 * y * ay_),
            y / (2 * x**2 + 2 * y**2) * (b1 - 2 * x * ax_ - 2 * y * ay_),
            b2 - az_,
        ])
        print("Q^c(0) =", Qc, "N")
        np.testing.assert_allclose(Qc, Q_54, rtol=1e-12)
        """
    ),
    md(
        """
        ## 4. Controllers and the closed loop

        A `TrackingProblem` couples the nominal system (Eq. (13)) and the actual one
        (Eq. (15)–(16)); both receive the same Q^c computed from the nominal state, and the actual
        system also receives Q^u = M u, u = u(e, ė, ∫e) with e = q_c − q (Eq. (17)).
        All gains are the paper's (Sect. 4.1).  `simulate` uses Dormand–Prince 5 with a fixed step
        of 1e-4 s, as the paper does.
        """
    ),
    code(
        """
        problem = smcjax.TrackingProblem(nominal=nominal, actual=actual, constraint=orbit, q0=q0, qd0=qd0)

        smc_bounds = dict(b=10.0, k=5.0, gamma=2.0, mu_min=0.1, mu_max=0.3)
        controllers = {
            "no control (Fig. 4)": smcjax.NoControl(),
            "PID, Eq. (57)": smcjax.PID(kp=-1200.0, ki=-3000.0, kd=-45.0),
            "sign SMC, Eq. (30)": smcjax.SignSMC(**smc_bounds),
            "continuous SMC, Eq. (38)": smcjax.DiagonalSMC(**smc_bounds, eps=1e-3, eta=0.0),
        }

        # Save a coarse grid for the figures plus every solver step of a 10 ms window
        # (the paper zooms on 8.40-8.41 s at T1 = 10 s).
        zoom_t0 = round(0.84 * T1, 4)
        zoom_ts = zoom_t0 + 1e-4 * np.arange(101)
        ts = np.unique(np.concatenate([np.linspace(0.0, T1, 1001), zoom_ts]))

        results = {}
        for name, ctrl in controllers.items():
            results[name] = smcjax.simulate(problem, ctrl, t1=T1, dt=1e-4, save_ts=ts)
            print(f"{name:26s} {results[name].status_name()}, {int(results[name].num_steps)} steps")
        """
    ),
    md(
        """
        ## 5. Numbers: tracking error, control cost ΔE (Eq. (58)), chattering

        The running metrics are accumulated during the solve (no dense output needed):
        max |e_i|, ΔE_i = ∫|u_i| dt, and the total variation Σ_k |u(t_{k+1}) − u(t_k)| over solver
        steps, which is large when the control chatters.
        """
    ),
    code(
        """
        header = f"{'controller':26s} {'max|e_x|':>9s} {'max|e_y|':>9s} {'max|e_z|':>9s} {'ΔE (m/s)':>9s} {'TV(u)':>10s}"
        print(header)
        print("-" * len(header))
        for name, r in results.items():
            m = r.metrics
            ex, ey, ez = np.asarray(m.max_abs_error)
            print(f"{name:26s} {ex:9.2e} {ey:9.2e} {ez:9.2e} "
                  f"{float(m.control_cost.sum()):9.4f} {float(m.total_variation.sum()):10.4g}")
        if not SMALL:
            print("\\npaper, Table 1 (Γ = 2): ΔE_total = 17.9139 m/s for the continuous SMC")
        print(f"\\nmax ‖δq̈‖∞ along the SMC run (Fig. 7): "
              f"{float(results['continuous SMC, Eq. (38)'].metrics.max_uncertainty_inf_norm):.3f} m/s² (Γ = 2)")
        """
    ),
    md(
        """
        ## 6. Figures

        Constraint errors of the nominal pendulum (Fig. 3) and of the uncontrolled actual one
        (Fig. 4); tracking errors q_c − q with PID (Fig. 5) and with the continuous SMC (Fig. 11);
        control u of the sign SMC (Fig. 9) and of the continuous SMC (Fig. 12); and the 10 ms zoom
        on u_y (Figs. 10 and 13): bang-bang chattering versus a smooth signal.
        """
    ),
    code(
        """
        tr = {name: r.trajectory for name, r in results.items()}
        smc, pid, sgn = "continuous SMC, Eq. (38)", "PID, Eq. (57)", "sign SMC, Eq. (30)"
        coords = ("x", "y", "z")

        fig, axs = plt.subplots(1, 2, figsize=(10, 3.2), sharey=True)
        for ax, (title, res) in zip(axs, [("nominal, Q^c only (Fig. 3)", tr[smc].residual),
                                          ("actual, u = 0 (Fig. 4)", tr["no control (Fig. 4)"].residual_actual)]):
            ax.plot(ts, res[:, 0], label="$e_1 = x^2+y^2-L^2/4$")
            ax.plot(ts, res[:, 1], label=r"$e_2 = z+\\sqrt{3}L/2$")
            ax.set(title=title, xlabel="t (s)")
        axs[0].set_ylabel("constraint error")
        axs[0].legend()
        fig.tight_layout()

        fig, axs = plt.subplots(2, 3, figsize=(12, 5), sharex=True)
        for row, name in enumerate((pid, smc)):
            for i, c in enumerate(coords):
                axs[row, i].plot(ts, tr[name].e[:, i])
                axs[row, i].set(title=f"{name}: $e_{c}$", ylabel="m")
        for ax in axs[-1]:
            ax.set_xlabel("t (s)")
        fig.tight_layout()

        fig, axs = plt.subplots(1, 2, figsize=(12, 3.2))
        for ax, name in zip(axs, (sgn, smc)):
            for i, c in enumerate(coords):
                ax.plot(ts, tr[name].u[:, i], label=f"$u_{c}$", lw=0.8)
            ax.set(title=f"control u, {name}", xlabel="t (s)", ylabel="m/s²")
            ax.legend()
        fig.tight_layout()

        window = (ts >= zoom_ts[0]) & (ts <= zoom_ts[-1])
        fig, ax = plt.subplots(figsize=(7, 3))
        for name in (sgn, smc):
            ax.plot(ts[window], tr[name].u[window, 1], ".-", ms=3, label=name)
        ax.set(title="$u_y$ over 10 ms (Figs. 10, 13)", xlabel="t (s)", ylabel="m/s²")
        ax.legend()
        plt.show()
        """
    ),
    md(
        """
        ## 7. What the run shows (checked, so this notebook fails if it stops being true)

        * every run finished;
        * the continuous SMC tracks better than the tuned PID on every axis (Sect. 4.1);
        * the sign SMC chatters: its control's total variation is orders of magnitude larger than
          that of the continuous SMC, whose ΔE is close to the PID's.
        """
    ),
    code(
        """
        assert not any(bool(r.diverged) for r in results.values())
        m = {name: r.metrics for name, r in results.items()}
        assert np.all(m[smc].max_abs_error < m[pid].max_abs_error)
        assert np.all(m[smc].max_abs_error < 0.01 * m["no control (Fig. 4)"].max_abs_error)
        assert float(m[sgn].total_variation.sum()) > 100 * float(m[smc].total_variation.sum())
        print("all checks passed")
        """
    ),
]

# --------------------------------------------------------------------------------------------
# 02: bring your own system (two-link planar arm, not in the paper)
# --------------------------------------------------------------------------------------------

USER_FUNCTIONS = """
def joints(q, p):
    \"\"\"Elbow and hand positions; q = (shoulder angle from horizontal, elbow angle).\"\"\"
    elbow = p["l1"] * jnp.array([jnp.cos(q[0]), jnp.sin(q[0])])
    hand = elbow + p["l2"] * jnp.array([jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])])
    return elbow, hand


def lagrangian(q, qd, t, p):
    (elbow, hand), (v_elbow, v_hand) = jax.jvp(lambda q_: joints(q_, p), (q,), (qd,))
    kinetic = 0.5 * p["m1"] * v_elbow @ v_elbow + 0.5 * p["m2"] * v_hand @ v_hand
    potential = p["g"] * (p["m1"] * elbow[1] + p["m2"] * hand[1])
    return kinetic - potential


def joint_friction(q, qd, t, p):
    return -p["c"] * qd


def hand_on_circle(q, t):
    _, hand = joints(q, NOMINAL)
    return hand - (CENTER + RADIUS * jnp.array([jnp.cos(OMEGA * t), jnp.sin(OMEGA * t)]))
"""

USER_SETUP = """
NOMINAL = dict(m1=1.0, m2=0.8, l1=1.0, l2=0.8, g=9.81, c=0.1)  # kg, m, m/s², N·m·s
ACTUAL = dict(NOMINAL, m1=1.3, m2=0.6, c=0.15)  # the real arm: other link masses, more friction
CENTER, RADIUS, OMEGA = jnp.array([1.0, 0.4]), 0.3, jnp.pi  # circle: 0.3 m radius, 2 s period

arm = smcjax.LagrangianSystem(lagrangian=lagrangian, params=NOMINAL,
                              nonconservative_forces=joint_friction)
real_arm = smcjax.LagrangianSystem(lagrangian=lagrangian, params=ACTUAL,
                                   nonconservative_forces=joint_friction)
requirement = smcjax.HolonomicConstraint(phi=hand_on_circle, alpha=20.0, beta=100.0)
problem = smcjax.TrackingProblem(nominal=arm, actual=real_arm, constraint=requirement,
                                 q0=jnp.array([0.0, 1.2]), qd0=jnp.zeros(2))
"""

USER_CONTROL = """
controller = smcjax.MatrixSMC(b=10.0, k=5.0, gamma=GAMMA, eps=0.05, lambda_max=LAMBDA_M, eta=0.0)
result = smcjax.simulate(problem, controller, t1=T1, dt=1e-4, save_ts=ts)
"""


def _count_lines(*sources: str) -> int:
    """Lines of user code: not blank, not a comment, not a docstring line."""
    n = 0
    for src in sources:
        for line in src.splitlines():
            s = line.strip()
            if s and not s.startswith("#") and not s.startswith('"""'):
                n += 1
    return n


USER_LINES = _count_lines(USER_FUNCTIONS, USER_SETUP, USER_CONTROL)

OWN_SYSTEM = [
    md(
        """
        # Bring your own system: a two-link arm whose hand must trace a circle

        This system is **not** in the paper.  A planar two-link arm moves in a vertical plane
        (point masses m₁ at the elbow and m₂ at the hand, viscous joint friction).  Its hand must
        follow a circle of radius 0.3 m once every 2 s.  Its mass matrix is full
        (non-diagonal), so we use the matrix continuous SMC of Eqs. (42), (46)–(48).

        You write only

        * the kinematics and the Lagrangian L = T − V (a plain function of q, q̇, t, params),
        * the requirement as a plain function φ(q, t) (hand position minus the moving target),
        * numbers: nominal and actual parameters, α, β, the controller's gains.

        `smcjax` derives M(q) = ∂²L/∂q̇², the forces Q, the constraint matrices A, b (Eq. (12a))
        and the FECM force Q^c (Eq. (8)) by automatic differentiation.  No hand-derived A, b or M.
        """
    ),
    _scale(
        """
        T1 = 2.0
        """,
        """
        T1 = 10.0
        """,
    ),
    IMPORTS,
    md(
        """
        ## What you write

        The physics, in plain JAX functions.  The velocities in T come from `jax.jvp` of the
        positions, so even the kinematics is differentiated for you.
        """
    ),
    ("code", _src(USER_FUNCTIONS)),
    md(
        """
        The nominal arm (what the designer believes), the real arm (heavier upper link, lighter
        hand load, more friction), the requirement stabilised by Eq. (10) with α = 20, β = 100,
        and the start: arm horizontal at the shoulder, elbow bent 1.2 rad, at rest — 0.35 m away
        from the target point.
        """
    ),
    ("code", _src(USER_SETUP)),
    md(
        """
        ## What smcjax derived for you

        The mass matrix is full.  As a check (smcjax does not need it) we compare it with the
        textbook two-link formula, and A with the hand Jacobian ∂(hand)/∂q.
        """
    ),
    code(
        """
        q0, qd0 = problem.q0, problem.qd0
        M = arm.mass_matrix(q0, 0.0)
        A, b = requirement.matrices(q0, qd0, 0.0)
        print("M(q0) =\\n", M)
        print("A(q0) =\\n", A, "\\nb(q0) =", b)
        print("Q(q0) =", arm.forces(q0, qd0, 0.0), "  Q^c(q0) =",
              smcjax.reference_control_force(arm, requirement, q0, qd0, 0.0))

        # checks only: textbook mass matrix of a two-link arm with point masses; hand Jacobian
        m1, m2, l1, l2 = (NOMINAL[k] for k in ("m1", "m2", "l1", "l2"))
        c2 = np.cos(q0[1])
        M_textbook = np.array([
            [(m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2, m2 * l2**2 + m2 * l1 * l2 * c2],
            [m2 * l2**2 + m2 * l1 * l2 * c2, m2 * l2**2],
        ])
        np.testing.assert_allclose(M, M_textbook, rtol=1e-12)
        np.testing.assert_allclose(A, jax.jacfwd(lambda q: joints(q, NOMINAL)[1])(q0), rtol=1e-12)
        """
    ),
    md(
        """
        ## Choosing the matrix-SMC gains

        Eq. (41) needs λ_M > ‖M_a(q)‖₂ for the *actual* arm and Eq. (21) needs Γ > ‖δq̈‖∞.
        The designer does not know the real arm, so we take λ_M = 1.5 × the largest eigenvalue of
        the nominal M over all elbow angles (M depends only on the elbow angle).  For Γ we look,
        as the paper's Fig. 7 does, at δq̈ of Eq. (20) along the nominal motion — here we peek at
        the real arm to do so; in practice Γ is a guess with a margin.

        The nominal motion is the same for every controller, so one uncontrolled run gives it.
        """
    ),
    code(
        """
        import equinox as eqx

        ts = jnp.linspace(0.0, T1, 101 * int(T1) + 1)
        uncontrolled = smcjax.simulate(problem, smcjax.NoControl(), t1=T1, dt=1e-4, save_ts=ts)
        nom = uncontrolled.trajectory  # nom.q, nom.qd: the nominal motion


        def uncertainty(q, qd, t):
            \"\"\"δq̈ of Eq. (20) on the nominal path (q_c = q).\"\"\"
            Qc = smcjax.reference_control_force(arm, requirement, q, qd, t)
            dMinv = real_arm.inverse_mass_matrix(q, t) - arm.inverse_mass_matrix(q, t)
            return real_arm.acceleration(q, qd, t) - arm.acceleration(q, qd, t) + dMinv @ Qc


        dqdd_inf = float(jnp.abs(jax.jit(jax.vmap(uncertainty))(nom.q, nom.qd, nom.ts)).max())
        elbow_angles = jnp.linspace(-jnp.pi, jnp.pi, 721)


        @eqx.filter_jit  # jit that lets a system (which holds Python functions) be an argument
        def eig(system):
            \"\"\"Eigenvalues of M(q) for every elbow angle (M does not depend on the shoulder angle).\"\"\"
            return jax.vmap(lambda th: jnp.linalg.eigvalsh(system.mass_matrix(jnp.array([0.0, th]), 0.0)))(elbow_angles)


        LAMBDA_M = 1.5 * float(eig(arm).max())
        GAMMA = float(np.ceil(1.5 * dqdd_inf))
        print(f"max ‖δq̈‖∞ on the nominal path = {dqdd_inf:.3f} rad/s²  ->  Γ = {GAMMA}")
        print(f"max ‖M‖₂ (nominal) = {float(eig(arm).max()):.3f}  ->  λ_M = {LAMBDA_M:.3f};"
              f"  true max ‖M_a‖₂ = {float(eig(real_arm).max()):.3f}")
        assert float(eig(real_arm).max()) < LAMBDA_M  # Eq. (41) holds for the real arm
        """
    ),
    md(
        """
        With f(s) = η s the matrix SMC is u = −ρ M⁻¹ s, ρ = λ_M(Γ + ‖Bė + Ke‖∞)/ε (Eqs. (47)–(48)),
        so the actual sliding variable relaxes at up to ρ/λ_min(M_a) per second.  An explicit
        step h must keep h·ρ/λ_min(M_a) below Dormand–Prince's stability limit (≈ 3.3):
        a smaller ε tracks better but needs a smaller step (or an implicit solver, e.g.
        `solver=diffrax.Kvaerno5()` with `rtol`/`atol`).  With ε = 0.05 and h = 1e-4 s:
        """
    ),
    code(
        """
        lam_min_real = float(eig(real_arm)[:, 0].min())
        rho0 = LAMBDA_M * GAMMA / 0.05
        print(f"ρ ≥ {rho0:.0f};  h·ρ/λ_min(M_a) ≈ {1e-4 * rho0 / lam_min_real:.2f} (worst elbow angle)")
        """
    ),
    md(
        """
        ## Control and simulate: two more lines
        """
    ),
    ("code", _src(USER_CONTROL)),
    md(
        """
        ## Results

        Tracking error e = q_c − q (joint angles of the real arm minus those of the nominal arm),
        and the constraint residual φ — the distance of the hand from the moving target point — of
        the nominal arm (driven by Q^c alone) and of the real arm (Q^c + M u).  The first second is
        the stabilisation transient of Eq. (10) from the 0.35 m initial offset.
        """
    ),
    code(
        """
        tr, tr0 = result.trajectory, uncontrolled.trajectory
        settled = np.asarray(tr.ts) >= 1.0
        dist_real = np.linalg.norm(tr.residual_actual, axis=1)
        dist_nom = np.linalg.norm(tr.residual, axis=1)
        dist_unc = np.linalg.norm(tr0.residual_actual, axis=1)
        m, m0 = result.metrics, uncontrolled.metrics
        print(f"status: {result.status_name()}, {int(result.num_steps)} steps, t1 = {T1} s")
        print(f"max |e| (rad), matrix SMC : {np.asarray(m.max_abs_error)}")
        print(f"max |e| (rad), no control : {np.asarray(m0.max_abs_error)}")
        print(f"|e(t1)| (rad), matrix SMC : {np.asarray(m.final_abs_error)}")
        print(f"hand-to-target distance for t >= 1 s (m): real arm + SMC max {dist_real[settled].max():.2e}, "
              f"nominal arm max {dist_nom[settled].max():.2e}, real arm uncontrolled max {dist_unc[settled].max():.2e}")
        print(f"hand-to-target distance at t1 (m): real arm + SMC {dist_real[-1]:.2e}, nominal arm {dist_nom[-1]:.2e}")
        print(f"ΔE = ∫|u| dt (rad/s): {np.asarray(m.control_cost)},  max|u| (rad/s²): {np.asarray(m.max_abs_control)}")
        print(f"measured max ‖δq̈‖∞ on the controlled run: {float(m.max_uncertainty_inf_norm):.3f} < Γ = {GAMMA}")
        """
    ),
    code(
        """
        fig, axs = plt.subplots(1, 3, figsize=(14, 4))
        phase = np.linspace(0, 2 * np.pi, 200)
        ax = axs[0]
        ax.plot(CENTER[0] + RADIUS * np.cos(phase), CENTER[1] + RADIUS * np.sin(phase), "k:", label="target circle")
        hand = lambda qs: jax.vmap(lambda q: joints(q, NOMINAL)[1])(qs)
        ax.plot(*hand(tr.q).T, label="nominal arm")
        ax.plot(*hand(tr.qc).T, "--", label="real arm + matrix SMC")
        ax.plot(*hand(tr0.qc).T, alpha=0.6, label="real arm, u = 0")
        ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)", title="hand path")
        ax.legend(fontsize=8)
        axs[1].plot(tr.ts, tr.e[:, 0], label=r"$e_{\\theta_1}$")
        axs[1].plot(tr.ts, tr.e[:, 1], label=r"$e_{\\theta_2}$")
        axs[1].set(xlabel="t (s)", ylabel="rad", title="tracking error $q_c - q$")
        axs[1].legend()
        axs[2].plot(tr.ts, tr.Qu[:, 0], label="shoulder")
        axs[2].plot(tr.ts, tr.Qu[:, 1], label="elbow")
        axs[2].set(xlabel="t (s)", ylabel="N·m", title="compensating torque $Q^u = M u$")
        axs[2].legend()
        fig.tight_layout()
        plt.show()
        """
    ),
    md(
        f"""
        ## What you had to write

        {USER_LINES} lines of code (the three code cells of "What you write", the set-up and
        "Control and simulate"): a Lagrangian, a friction law, a constraint function and numbers.
        Changing the arm (add a link, make the links rods) means editing `joints` and `lagrangian`;
        changing the task means editing `hand_on_circle`.

        Checked below, so the notebook fails if it stops being true: the run finished, the matrix
        SMC reduces the tracking error more than 100-fold compared with no compensation, and after
        the transient the real arm's hand stays within 1 mm of the target.
        """
    ),
    code(
        """
        assert not bool(result.diverged)
        assert np.all(m.max_abs_error < 0.01 * m0.max_abs_error)
        assert dist_real[settled].max() < 1e-3
        assert float(m.max_uncertainty_inf_norm) < GAMMA
        print("all checks passed")
        """
    ),
]

# --------------------------------------------------------------------------------------------
# 03: Monte-Carlo robustness sweep (spherical pendulum, many uncertain actual systems)
# --------------------------------------------------------------------------------------------

MONTE_CARLO = [
    md(
        """
        # Robustness: one controller, many uncertain pendulums

        The paper tests each controller on **one** actual system (Sect. 4.1: m_a = 6 kg,
        g_a = 9.81 m/s², C_D,a = 0.47 against the nominal 5 kg, 9 m/s², 0.6).  Here we draw many
        actual pendulums from an uncertainty set around the nominal model, simulate each closed
        loop (nominal Eq. (13) + actual Eq. (16), the same Q^c, the compensator u) and look at the
        *distribution* of tracking error and control cost:

        1. a sweep of the paper's continuous SMC (`diag-smc`, Eq. (38)) with `smcjax.studies.sweep.run_sweep`,
           its summary statistics and the figures of `smcjax.plots.sweep`;
        2. PID (Eq. (57)) and the sign SMC (Eq. (30)) over **the same draws**;
        3. how often the paper's assumptions hold — ‖δq̈‖∞ < Γ (Eq. (21)) and
           μ_m < 1/μ_i < μ_M (Eq. (29)) — on the default set and on a wider "stress" set.

        The same sweep from a shell: `smcjax sweep spherical-pendulum --controller diag-smc
        --draws 1000 --plot --out sweep-diag` (chunked, sharded over all JAX devices, resumable).
        `SCALE = "full"` runs 256 draws over the paper's 10 s; the test suite runs 16 draws over 1 s.
        """
    ),
    _scale(
        """
        DRAWS = 16
        T1 = 1.0
        TRAJ = 8
        TRAJ_POINTS = 101
        """,
        """
        DRAWS = 256
        T1 = 10.0
        TRAJ = 32
        TRAJ_POINTS = 201
        """,
    ),
    IMPORTS,
    md(
        """
        ## The uncertainty set

        Each actual parameter is drawn uniformly in nominal × (1 ± spread).  The default set for
        the spherical pendulum (`smcjax.studies.uncertainty.DEFAULT_SPREADS`) is a box that contains the
        paper's actual draw.  Draw i depends only on (seed, i), so every controller below sees
        exactly the same pendulums, and a sweep does not depend on the chunk size or device count.
        """
    ),
    code(
        """
        import warnings

        from smcjax.plots import sweep as sweep_plots
        from smcjax.studies.stats import describe
        from smcjax.studies.sweep import print_summary, run_sweep
        from smcjax.systems import get_example
        from smcjax.studies.uncertainty import DEFAULT_SPREADS

        warnings.filterwarnings("ignore", message="IProgress not found")  # tqdm.auto without ipywidgets
        example = get_example("spherical-pendulum")
        spread = DEFAULT_SPREADS[example.name]
        print("nominal            :", dict(example.nominal_params))
        print("paper's actual draw:", dict(example.actual_params))
        print("spread (relative)  :", spread)
        print("box                :", {k: (round(v * (1 - spread[k]), 4), round(v * (1 + spread[k]), 4))
                                      for k, v in example.nominal_params.items()})
        print("diag-smc gains     :", dict(example.gains["diag-smc"]), "(paper, Sect. 4.1)")
        """
    ),
    md(
        """
        ## 1. A sweep of the continuous SMC

        `run_sweep` compiles one batched simulation per chunk of draws (here the whole sweep is one
        chunk) with the paper's integrator (Dormand–Prince 5, fixed step 1e-4 s) and returns per-draw
        arrays (`result.arrays`: every metric of `smcjax run`, the parameters, diverged flags,
        solver status, the assumption flags), metadata and a summary (`result.summary`, also
        written as `summary.json` when `out=` is given).  `trajectories=N` also keeps e(t), u(t)
        of the first N draws for the error-band figure.
        """
    ),
    code(
        """
        SEED = 0
        TOL = 1e-3  # report the fraction of draws with max_t |e_i| <= 1 mm
        common = dict(draws=DRAWS, seed=SEED, chunk=DRAWS, t1=T1, tolerances={"max_abs_error": TOL},
                      progress=False)
        smc = run_sweep(example, "diag-smc", trajectories=TRAJ, traj_points=TRAJ_POINTS, **common)
        print_summary(smc.summary)
        """
    ),
    code(
        """
        p = smc.params()
        e_inf = np.max(smc.arrays["max_abs_error"], axis=1)  # max_t ‖e(t)‖∞ per draw
        print(f"{'draw':>4} {'m (kg)':>8} {'g (m/s²)':>9} {'C_D':>6} {'max‖e‖∞ (m)':>12} {'ΔE (m/s)':>9}")
        for i in range(5):
            print(f"{i:4d} {p['m'][i]:8.3f} {p['g'][i]:9.3f} {p['cd'][i]:6.3f} {e_inf[i]:12.3e} "
                  f"{smc.arrays['control_cost'][i].sum():9.4f}")
        """
    ),
    md(
        """
        ### Figures

        Quantile bands of e(t) = q_c − q over the saved draws, histograms of max_t |e_i| and of
        ΔE_i = ∫|u_i| dt (Eq. (58)), and the worst error of each draw against each drawn parameter
        (with Spearman's rank correlation: which uncertainty hurts most).
        """
    ),
    code(
        """
        sweep_plots.error_bands(smc)
        sweep_plots.metric_histograms(smc)
        sweep_plots.metric_vs_parameters(smc, "max_abs_error")
        plt.show()
        """
    ),
    md(
        """
        ## 2. PID and sign SMC over the same draws

        The paper's PID (Eq. (57), gains of Sect. 4.1) and the conventional sign SMC (Eq. (30), the
        same B, K, Γ, μ bounds) on the same pendulums.  Statistics are over the non-diverged draws;
        CVaR₉₅ is the mean of the worst 5 %.
        """
    ),
    code(
        """
        sweeps = {
            "diag-smc": smc,
            "pid": run_sweep(example, "pid", trajectories=TRAJ, traj_points=TRAJ_POINTS, **common),
            "sign-smc": run_sweep(example, "sign-smc", **common),
        }
        for name, r in sweeps.items():  # the same draws for every controller
            for k, v in r.params().items():
                np.testing.assert_array_equal(v, smc.params()[k], err_msg=f"{name}: draws differ")


        def row(r):
            a, ok = r.arrays, ~r.arrays["diverged"]
            e = describe(np.max(a["max_abs_error"], axis=1)[ok])
            dE = describe(a["control_cost"].sum(axis=1)[ok])
            tv = describe(a["total_variation"].sum(axis=1)[ok])
            held = (r.summary["assumptions"] or {}).get("assumptions_held")
            return (f"{r.summary['diverged_draws']:>4d} {e['q50']:9.2e} {e['q95']:9.2e} {e['max']:9.2e} "
                    f"{e['cvar95']:9.2e} {dE['q50']:8.3f} {dE['q95']:8.3f} {tv['q50']:9.3g} "
                    f"{r.summary['within_tolerance']['max_abs_error']['fraction']:8.2f} "
                    + ("     n/a" if held is None else f"{held['fraction']:8.2f}"))


        print(f"{DRAWS} draws, t1 = {T1} s;  e = max_t ‖e‖∞ (m), ΔE = Σ_i ∫|u_i| dt (m/s), TV = Σ_i TV(u_i) (m/s²)")
        print(f"{'controller':10s} {'div':>4s} {'e q50':>9s} {'e q95':>9s} {'e max':>9s} {'e cvar95':>9s} "
              f"{'ΔE q50':>8s} {'ΔE q95':>8s} {'TV q50':>9s} {'e<=1mm':>8s} {'assump.':>8s}")
        for name, r in sweeps.items():
            print(f"{name:10s} " + row(r))
        """
    ),
    code(
        """
        fig, axs = plt.subplots(1, 3, figsize=(13, 3.6))
        names = list(sweeps)
        for ax, (label, f) in zip(axs, [
            ("max_t ‖e‖∞ (m)", lambda a: np.max(a["max_abs_error"], axis=1)),
            ("ΔE = Σ_i ∫|u_i| dt (m/s), Eq. (58)", lambda a: a["control_cost"].sum(axis=1)),
            ("total variation of u (m/s²)", lambda a: a["total_variation"].sum(axis=1)),
        ]):
            ax.boxplot([f(r.arrays)[~r.arrays["diverged"]] for r in sweeps.values()], whis=(1, 99))
            ax.set_xticks(range(1, len(names) + 1), names)
            ax.set(yscale="log", title=label)
            ax.grid(alpha=0.3)
        fig.suptitle(f"the same {DRAWS} uncertain pendulums (whiskers 1–99 %)")
        fig.tight_layout()

        ratio = np.max(sweeps["pid"].arrays["max_abs_error"], axis=1) / e_inf
        print(f"per draw, PID's max_t‖e‖∞ / continuous SMC's: min {ratio.min():.1f}, median {np.median(ratio):.1f}")
        sweep_plots.error_bands(sweeps["pid"])
        plt.show()
        """
    ),
    md(
        """
        ## 3. Do the paper's assumptions hold?

        The continuous SMC's guarantees (Sect. 3) need, for the *actual* system,

        * ‖δq̈‖∞ < Γ (Eq. (21)), δq̈ of Eq. (20) — checked with max_t ‖δq̈(t)‖∞ over the solver steps;
        * M_a diagonal (Eq. (27)) and μ_m < 1/μ_i < μ_M for its diagonal entries μ_i (Eq. (29));
          here M_a = m_a I, so this is 1/μ_M < m_a < 1/μ_m, i.e. 3.33 kg < m_a < 10 kg.

        `run_sweep` flags both per draw (`assume_gamma`, `assume_mass`, `assumptions_held`) and
        reports their fractions.  On the default set they hold everywhere.  A wider **stress** set
        (m ± 60 %, g ± 30 %, C_D ± 50 %) breaks them on part of the draws; it reuses the compiled
        sweep (only the parameter values change).  We recompute the flags from the drawn
        parameters to show what they mean.  The assumptions are *sufficient* conditions for the
        bound on the error: where they fail, the table shows what actually happened.
        """
    ),
    code(
        """
        for name in ("diag-smc", "sign-smc"):
            fr = {k: v["fraction"] for k, v in sweeps[name].summary["assumptions"].items()}
            print(f"default set, {name}: {fr}")

        STRESS = dict(m=0.6, g=0.3, cd=0.5)
        stress = run_sweep(example, "diag-smc", spread=STRESS, **common)
        print()
        print_summary(stress.summary)

        a, gains = stress.arrays, example.gains["diag-smc"]
        m_a = a["param_m"]
        mass_ok = (gains["mu_min"] < 1 / m_a) & (1 / m_a < gains["mu_max"])  # Eq. (29), M_a = m_a I
        gamma_ok = a["max_uncertainty_inf_norm"] < gains["gamma"]  # Eq. (21)
        np.testing.assert_array_equal(mass_ok, a["assume_mass"])
        np.testing.assert_array_equal(gamma_ok, a["assume_gamma"])
        held = a["assumptions_held"]
        e_stress = np.max(a["max_abs_error"], axis=1)
        print()
        for label, sel in (("all assumptions held", held), ("Eq. (21) violated", ~gamma_ok),
                           ("Eq. (29) violated", ~mass_ok)):
            if sel.any():
                print(f"{label:22s}: {int(sel.sum()):4d} draws, max_t‖e‖∞ median {np.median(e_stress[sel]):.2e}, "
                      f"max {e_stress[sel].max():.2e} m, diverged {int(a['diverged'][sel].sum())}")
            else:
                print(f"{label:22s}:    0 draws")
        """
    ),
    code(
        """
        fig = sweep_plots.metric_vs_parameters(stress, "max_uncertainty_inf_norm")
        for ax in fig.axes:
            ax.axhline(gains["gamma"], color="k", ls="--", lw=1)
        fig.axes[0].set_ylabel("max_t ‖δq̈‖∞ (m/s²); dashed: Γ")
        fig = sweep_plots.metric_vs_parameters(stress, "max_abs_error")
        ax = fig.axes[0]  # the m_a panel: Eq. (29) holds between the dotted lines
        lim = ax.get_xlim()
        for x in (1 / gains["mu_max"], 1 / gains["mu_min"]):
            ax.axvline(x, color="k", ls=":", lw=1)
        ax.set_xlim(lim)
        plt.show()
        """
    ),
    md(
        """
        ## What the sweeps show (checked, so this notebook fails if it stops being true)

        * no draw diverged on the default set, for any controller;
        * the continuous SMC tracks better than PID on **every** draw, and every draw stays within
          1 mm;
        * the sign SMC chatters: the median total variation of its control is more than 100× that
          of the continuous SMC;
        * on the default set the paper's assumptions hold on every draw; on the stress set they
          fail on some draws but not all, and the flags agree with Eqs. (21) and (29) recomputed
          from the draws (checked above).
        """
    ),
    code(
        """
        assert all(r.summary["diverged_draws"] == 0 for r in sweeps.values())
        assert np.all(np.max(sweeps["pid"].arrays["max_abs_error"], axis=1) > e_inf)
        assert smc.summary["within_tolerance"]["max_abs_error"]["fraction"] == 1.0
        tv = {name: np.median(r.arrays["total_variation"].sum(axis=1)) for name, r in sweeps.items()}
        assert tv["sign-smc"] > 100 * tv["diag-smc"]
        for name in ("diag-smc", "sign-smc"):
            assert all(v["fraction"] == 1.0 for v in sweeps[name].summary["assumptions"].values())
        assert 0.0 < stress.summary["assumptions"]["assumptions_held"]["fraction"] < 1.0
        print("all checks passed")
        """
    ),
]

# --------------------------------------------------------------------------------------------
# 04: gain tuning with optax, judged on held-out draws
# --------------------------------------------------------------------------------------------

GAIN_TUNING = [
    md(
        """
        # Tuning the sliding-mode gains by gradient descent

        The paper picks the continuous SMC's gains by hand (Sect. 4.1: B = 10 I, K = 5 I,
        ε = 1e-3, η = 0 in Eqs. (23), (32), (37)–(38)).  Because the whole closed loop is a JAX
        program, `jax.grad` gives the derivative of a tracking loss with respect to the gains
        *through the simulation*, and optax can tune them:

        1. draw a few **training** pendulums from the uncertainty set (and other, **held-out** ones);
        2. minimise the mean integral squared error Σ_i ∫ e_i² dt over the training draws, with the
           control effort held at the paper's, ΔE ≤ ΔE(paper gains) (Eq. (58)), with Adam;
        3. compare the paper's gains with the tuned ones on the held-out draws, over the paper's
           integrator;
        4. reuse the tuned gains from the command line (`smcjax run --gain ...`).

        `smcjax.studies.tuning_run.tune_and_evaluate` does 1–3 (it is what `smcjax tune` runs);
        `smcjax.studies.tune.tune` is the optimisation alone.  `SCALE = "full"` trains on 8 draws over 1 s for
        40 steps and evaluates 16 held-out draws over the paper's 10 s; the test suite trains on
        2 draws over 0.2 s for 10 steps and evaluates 4 draws over 0.5 s.
        """
    ),
    _scale(
        """
        DRAWS = 2
        STEPS = 10
        T_TRAIN = 0.2
        HELDOUT = 4
        T_HELDOUT = 0.5
        """,
        """
        DRAWS = 8
        STEPS = 40
        T_TRAIN = 1.0
        HELDOUT = 16
        T_HELDOUT = 10.0
        """,
    ),
    IMPORTS,
    code(
        """
        import json
        import shlex
        import tempfile

        from smcjax.plots.tuning import plot_loss_curve
        from smcjax.systems import get_example
        from smcjax.studies.tune import LossSpec, gains_command, s_gain, sample_draws
        from smcjax.studies.tuning_run import tune_and_evaluate

        # (re)select the inline backend: importing smcjax.plots.tuning may have selected Agg
        %matplotlib inline
        """
    ),
    md(
        """
        ## Training and held-out draws

        `sample_draws` uses the same uncertainty set and random streams as `smcjax sweep`
        (notebook 03): draw i of seed s is the same pendulum everywhere.  Training and held-out
        draws use different seeds.
        """
    ),
    code(
        """
        SYSTEM, CONTROLLER = "spherical-pendulum", "diag-smc"
        SEED, HELDOUT_SEED = 0, 1000
        example = get_example(SYSTEM)
        for label, seed, n in (("training", SEED, DRAWS), ("held-out", HELDOUT_SEED, HELDOUT)):
            d = sample_draws(SYSTEM, n, seed)
            print(f"{label} draws (seed {seed}):")
            for i in range(n):
                print(f"   m = {float(d['m'][i]):.3f} kg, g = {float(d['g'][i]):.3f} m/s², C_D = {float(d['cd'][i]):.3f}")
        paper = dict(example.gains[CONTROLLER])
        print("paper gains:", paper)
        """
    ),
    md(
        """
        ## What is tuned, and why the result is always a valid controller

        We tune b, k, ε, η (B = b I, K = k I) and keep Γ, μ_m, μ_M.  The optimiser moves
        unconstrained θ and the gains are b = e^θ_b, k = e^θ_k (B > 0, K ≥ 0, Eq. (23)),
        η ≥ 0, ε > 0 — every step of Adam is a valid controller.

        Lowering ε always tightens the bound of Eq. (32), so left alone the optimiser would raise
        the coefficient of s in Eq. (38), c = Γ/(ε μ_m) + η, until the explicit integrator goes
        unstable (Dormand–Prince needs h·c/m_a ≲ 3.3).  `max_s_gain` caps c by construction; with
        c ≤ 5·10⁴ and h = 2·10⁻⁴ s, h·c/m_a ≤ 2.5 for m_a ≥ 4 kg.  The paper's gains have
        c = 2·10⁴.

        The loss: each term is divided by its value for the paper's gains on the training draws
        (so the paper's gains score 1), averaged over draws (`reduce="cvar"` would average the
        worst draws instead), plus a quadratic penalty when ΔE exceeds `effort_limit` × ΔE(paper).
        """
    ),
    code(
        """
        CAP = 5e4
        print(f"paper's c = Γ/(ε μ_m) + η = {s_gain(CONTROLLER, paper):.4g}  (cap {CAP:.0e})")
        loss = LossSpec(weights={"ise": 1.0}, reduce="mean", effort_limit=1.0)

        out_dir = tempfile.mkdtemp(prefix="smcjax-tune-")
        report = tune_and_evaluate(
            SYSTEM, CONTROLLER, out=out_dir,
            draws=DRAWS, seed=SEED, steps=STEPS, optimizer="adam", lr=0.1, loss=loss,
            tuned=("b", "k", "eps", "eta"), max_s_gain=CAP, t1=T_TRAIN, dt=2e-4,
            heldout_draws=HELDOUT, heldout_seed=HELDOUT_SEED, heldout_sim=dict(t1=T_HELDOUT),
        )
        plt.close("all")  # tune_and_evaluate also saved its figures as PNG files in out_dir
        tr = report["training"]
        print(f"\\n{tr['seconds_per_step']:.2f} s per optimisation step (value and gradient over {DRAWS} draws), "
              f"compile {tr['compile_seconds']:.1f} s, peak RSS {tr['peak_rss_mb']:.0f} MB")
        print("files:", report["files"])
        """
    ),
    md(
        """
        ## Loss curve

        Training loss per optimisation step (1 = the paper's gains) and the effort ratio
        ΔE/ΔE(paper), which the penalty keeps at or below 1.
        """
    ),
    code(
        """
        plot_loss_curve(report)
        plt.show()
        curve = report["loss_curve"]
        print(f"training loss: step 0 {curve[0]['loss']:.4f} -> best {min(h['loss'] for h in curve if h['accepted']):.4f}; "
              f"rejected steps: {sum(not h['accepted'] for h in curve)}")
        """
    ),
    md(
        """
        ## Held-out evaluation: paper gains vs tuned gains

        Both gain sets on the held-out draws with the paper's integrator (fixed step 1e-4 s) over
        `T_HELDOUT` (the paper's 10 s at full scale).  The loss and effort ratio are normalised by the paper's gains on these
        draws (so the paper's gains score 1 by definition).
        """
    ),
    code(
        """
        h = report["heldout"]
        tuned = report["gains"]
        print(f"{'gain':8s} {'paper':>12s} {'tuned':>12s}")
        for k in paper:
            print(f"{k:8s} {paper[k]:12.5g} {tuned[k]:12.5g}")
        print(f"{'c':8s} {s_gain(CONTROLLER, paper):12.5g} {s_gain(CONTROLLER, tuned):12.5g}   (Γ/(ε μ_m) + η, cap {CAP:.0e})")
        print()
        print(f"held-out: {h['draws']} draws (seed {h['seed']}), t1 = {h['sim']['t1']} s, dt = {h['sim']['dt']}")
        print(f"{'':28s} {'paper':>11s} {'tuned':>11s} {'tuned/paper':>12s}")
        for key, stat, label in (("ise", "mean", "ISE Σ∫e² dt (m² s), mean"), ("max_error", "max", "max_t |e| summed, worst"),
                                 ("effort", "mean", "ΔE (m/s), mean"), ("chattering", "mean", "TV(u) (m/s²), mean")):
            p_, t_ = h["initial"]["metrics"][key][stat], h["tuned"]["metrics"][key][stat]
            print(f"{label:28s} {p_:11.4g} {t_:11.4g} {t_ / p_:12.3f}")
        for key in ("objective", "effort_ratio"):
            print(f"{key:28s} {h['initial']['metrics'][key]:11.4g} {h['tuned']['metrics'][key]:11.4g}")
        print(f"{'diverged draws':28s} {h['initial']['diverged_draws']:11d} {h['tuned']['diverged_draws']:11d}")
        """
    ),
    code(
        """
        from IPython.display import Image, display

        display(Image(filename=f"{out_dir}/error_bands.png"))  # e(t) over the held-out draws, before vs after
        """
    ),
    md(
        """
        ## Reusing the tuned gains

        The report carries the command lines that reuse the gains: `smcjax run` (the paper's actual
        pendulum) and `smcjax sweep` (a robustness sweep as in notebook 03).  From a shell,
        `smcjax tune spherical-pendulum --draws 8 --steps 40` writes the same report to
        `tune-spherical-pendulum-diag-smc/tuning.json`.  Here we call the CLI in-process (it is
        what the `smcjax` command runs) for the paper's and the tuned gains on the paper's actual
        pendulum (m_a = 6 kg, g_a = 9.81, C_D,a = 0.47: one more pendulum the tuning never saw).
        """
    ),
    code(
        """
        from smcjax.cli import main as smcjax_cli

        print(report["run_command"])
        print(report["sweep_command"])
        print()
        runs = {}
        for label, cmd in (("paper", gains_command(SYSTEM, CONTROLLER, paper)), ("tuned", report["run_command"])):
            path = f"{out_dir}/run_{label}.json"
            argv = shlex.split(cmd)[1:] + ["--t1", str(T_HELDOUT), "--json", path]
            print("$", "smcjax", " ".join(argv))
            assert smcjax_cli(argv) == 0
            with open(path) as f:
                runs[label] = json.load(f)
        ise = {k: sum(r["integral_squared_error"]) for k, r in runs.items()}
        dE = {k: sum(r["control_cost"]) for k, r in runs.items()}
        print(f"\\npaper's actual pendulum, t1 = {T_HELDOUT} s: ISE paper {ise['paper']:.4g}, tuned {ise['tuned']:.4g} "
              f"(ratio {ise['tuned'] / ise['paper']:.3f});  ΔE paper {dE['paper']:.4f}, tuned {dE['tuned']:.4f} m/s")
        """
    ),
    md(
        """
        ## Checked, so this notebook fails if it stops being true

        * training lowered the loss and no held-out draw diverged;
        * on the held-out draws the tuned gains have a lower ISE than the paper's, at a control
          effort within 5 % of the paper's;
        * the tuned gains are valid and respect the cap: ε > 0, η ≥ 0, b > 0, k ≥ 0, c ≤ 5·10⁴;
        * `smcjax run` with the printed `--gain` options used exactly the tuned gains, and on the
          paper's actual pendulum the tuned gains track better (lower ISE).
        """
    ),
    code(
        """
        assert min(h["loss"] for h in curve if h["accepted"]) < curve[0]["loss"]
        assert h["initial"]["diverged_draws"] == 0 and h["tuned"]["diverged_draws"] == 0
        assert h["tuned"]["metrics"]["ise"]["mean"] < h["initial"]["metrics"]["ise"]["mean"]
        assert h["tuned"]["metrics"]["effort_ratio"] < 1.05
        assert tuned["eps"] > 0 and tuned["eta"] >= 0 and tuned["b"] > 0 and tuned["k"] >= 0
        assert s_gain(CONTROLLER, tuned) <= CAP * (1 + 1e-9)
        assert all(runs["tuned"]["gains"][k] == tuned[k] for k in tuned)
        assert ise["tuned"] < ise["paper"] and not runs["tuned"]["diverged"]
        print("all checks passed")
        """
    ),
]

NOTEBOOKS: dict[str, list[tuple[str, str]]] = {
    "01_quickstart.ipynb": QUICKSTART,
    "02_your_own_system.ipynb": OWN_SYSTEM,
    "03_monte_carlo.ipynb": MONTE_CARLO,
    "04_gain_tuning.ipynb": GAIN_TUNING,
}


def build(name: str) -> nbformat.NotebookNode:
    """The notebook ``name`` as an nbformat object (no outputs, deterministic cell ids)."""
    stem = name.split("_", 1)[0]
    cells = []
    for i, (kind, source) in enumerate(NOTEBOOKS[name]):
        make = new_code_cell if kind == "code" else new_markdown_cell
        cells.append(make(source=source, id=f"nb{stem}-cell{i:02d}"))
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    nbformat.validate(nb)
    return nb


def main(argv: list[str] | None = None) -> int:
    for name in NOTEBOOKS:
        nbformat.write(build(name), HERE / name)
        print(f"wrote {HERE / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
