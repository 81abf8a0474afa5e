/*
 * smcjax C peer: the paper's closed loops as a plain scalar C program (benchmarks/c_peer).
 *
 * Cho, Wanichanon & Udwadia (2018), "Continuous sliding mode controllers for multi-input
 * multi-output systems".  One trajectory integrates, with one Runge-Kutta method, the state
 *
 *     y = (q, q', q_c, q_c', int e, Delta E, int e^2)        (7 blocks of 3 = 21 doubles)
 *
 *   nominal   q''  = a + M^-1 Q^c                                 Eq. (7)/(13)
 *   actual    q_c'' = a_a + M_a^-1 (Q^c + M u)                    Eq. (16), Q^u = M u
 *   Q^c = A^T (A M^-1 A^T)^+ (b - A a), from the nominal state    Eq. (8)
 *   e = q_c - q (Eq. (17)), u = u(e, e', int e), Delta E_i = int |u_i| dt (Eq. (58))
 *   delta q'' = (a_a - a) + (M_a^-1 - M^-1) Q^c                   Eq. (20)
 *
 * Systems (written from the paper's formulas, not from smcjax's code):
 *   1  spherical pendulum with drag, Sect. 4.1: a of Eq. (49)/(56), M = m I (Eq. (50)),
 *      holonomic orbit x^2+y^2 = L^2/4, z = -sqrt(3)/2 L (Eq. (51)) stabilised with
 *      alpha = 6, beta = 5 (Eq. (53)), Q^c in the closed form of Eq. (54); q0 of Eq. (52).
 *   2  planar triple pendulum, Sect. 4.2: M of Eq. (60), Q of Eq. (61), the nonholonomic
 *      energy constraint E_1/m_1 = 0 (Eq. (62)) stabilised by Eq. (63) with
 *      alpha = 0.1 ||A||_2^2, i.e. A = [L1^2 th1', 0, 0], b of Eq. (64); the single-row
 *      FECM force Q^c = A^T (b - A a) / (A M^-1 A^T) with the Moore-Penrose rule g^+ = 0 for
 *      |g| <= max(10 eps |g|, DBL_MIN); M^-1 by the 3x3 adjugate.
 * Controllers:
 *   1  diagonal continuous SMC, Eqs. (34)-(35) with f(s) = eta s (Eq. (37)); m_i = M_ii
 *   2  matrix continuous SMC, Eqs. (42), (46)-(48): u = -M^-1 rho s,
 *      rho = lambda_M Gamma/eps + lambda_M ||B e' + K e||_inf / eps + eta
 *   with s = e' + B e + K int e (Eq. (24)).
 * Integrators (Dormand-Prince 5(4), diffrax's Dopri5 tableau, embedded pair of Shampine):
 *   0  fixed step on the grid t_k = k h, the last step clipped to t1 (n steps given);
 *   1  adaptive: diffrax's PIDController defaults (I-controller, safety 0.9, factormin 0.2,
 *      factormax 10, accepted steps never shrink, rejected ones shrink by <= 0.9), error norm
 *      RMS over the 15 dynamic states of err / (atol + rtol max(|y0|, |y1|)), a step that
 *      would end within 100 ulp of t1 clipped to t1 (a rejected one to the midpoint), the
 *      initial step given (the driver passes 0.01 s for diffrax's dt0=None, see
 *      c_peer.simulate) or, for dt <= 0, the Hairer-Wanner estimate of diffrax's
 *      _select_initial_step.
 *   2  adaptive Rodas5P (L-stable Rosenbrock, 8 stages, smcjax's tableau), the same controller
 *      with error order 5, the Jacobian of the dynamic states by forward differences once per
 *      accepted step, W = I/(h gamma) - J by LU with partial pivoting (see run_rodas);
 *   3  CVODE's variable-order BDF (SUNDIALS CVODES, Newton + dense LU, its own Jacobian
 *      difference quotients and step/order control; built with -DWITH_CVODE, see run_cvode).
 *   A trajectory that turns non-finite: fixed step, NaN metrics; adaptive, status 9 as soon as
 *   the step is not a finite positive number.
 * Monitors after every accepted step, from the signals at the step's end (the FSAL stage):
 *   max|e_i|, max|e_i'|, max|u_i|, sum |u_i(t_k+1) - u_i(t_k)|, max ||delta q''||_inf; at t0
 *   the extrema start from the signals at t0 and the total variation from 0.  Methods 2 and 3
 *   also take max|e|, max|e'|, max ||delta q''|| over the steps' cubic Hermite interpolants
 *   (as smcjax's adaptive kernel for its Rosenbrock methods; see monitors_update_hermite).
 *
 * Usage:  closed_loop INPUT OUTPUT START COUNT
 *   INPUT  (binary, native endianness): 8 int64 header
 *            magic 0x534D43504545, version 1, system, controller, method (0-3 above), n_draws,
 *            max_steps, n_fixed_steps
 *          then doubles: t1, dt (fixed step; adaptive: initial step, <= 0 = the estimate),
 *            rtol, atol, nominal[4], gains[8] = (b, k, gamma, eps, mu_min, mu_max,
 *            lambda_max, eta), actual[n_draws][4] (spherical: m, g, cd, -; triple: m1, m2,
 *            m3, g); nominal is laid out the same way.
 *   OUTPUT (binary doubles): COUNT rows of NOUT values for draws START .. START+COUNT-1,
 *          laid out as the O_* offsets below (the last two: wall and CPU seconds of the
 *          trajectory).
 */
#define _POSIX_C_SOURCE 200809L /* clock_gettime */
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define NS 21   /* integrated states */
#define NDYN 15 /* states that steer the step (q, q', q_c, q_c', int e) */
#define NOUT 30

/* output row layout */
enum {
    O_MAX_E = 0, O_MAX_ED = 3, O_DE = 6, O_MAX_U = 9, O_TV = 12, O_ISE = 15, O_FINAL_E = 18,
    O_DQ = 21, O_RESID = 22, O_STEPS = 24, O_ACCEPTED = 25, O_REJECTED = 26, O_STATUS = 27,
    O_SECONDS = 28, O_CPU_SECONDS = 29
};
enum { SYS_SPHERICAL = 1, SYS_TRIPLE = 2 };
enum { CTRL_DIAG = 1, CTRL_MATRIX = 2 };
enum { METHOD_FIXED = 0, METHOD_DP5 = 1, METHOD_RODAS5P = 2, METHOD_CVODE = 3 };
enum { STATUS_OK = 0, STATUS_MAX_STEPS = 1, STATUS_NONFINITE = 9 };

/* Sect. 4.1 constants */
#define SPH_L 3.0
#define SPH_S_REF (0.01 * 3.14159265358979323846)
#define SPH_RHO0 1.2754
#define SPH_ALPHA 6.0
#define SPH_BETA 5.0
/* Sect. 4.2 rod lengths */
#define TRI_L1 1.0
#define TRI_L2 1.5
#define TRI_L3 2.0

typedef struct {
    int system, controller;
    double nom[4], act[4];
    double b, k, gamma, eps, mu_min, mu_max, lambda_max, eta;
    /* per-draw constants (set by prepare(); divisions hoisted out of the right-hand side) */
    double c_s;          /* diag-smc: Gamma / (eps mu_m) */
    double inv_mu[2];    /* diag-smc: 1/mu_m, 1/mu_M */
    double rho0, lam_eps; /* matrix-smc: lambda_M Gamma / eps, lambda_M / eps */
    double inv_m, inv_ma, drag, drag_a, dinv; /* spherical: 1/m, 1/m_a, drag factors, 1/m_a - 1/m */
    double inv_mdiag[3]; /* 1 / M_ii (constant for both systems) */
} Model;

typedef struct {
    double e[3], ed[3], u[3], dq[3], dq_inf;
} Signals;

/* Dormand-Prince 5(4) as in diffrax's Dopri5: a (rows of stages 2..7), b, and b - b_hat */
static const double A2[1] = {1.0 / 5};
static const double A3[2] = {3.0 / 40, 9.0 / 40};
static const double A4[3] = {44.0 / 45, -56.0 / 15, 32.0 / 9};
static const double A5[4] = {19372.0 / 6561, -25360.0 / 2187, 64448.0 / 6561, -212.0 / 729};
static const double A6[5] = {9017.0 / 3168, -355.0 / 33, 46732.0 / 5247, 49.0 / 176,
                             -5103.0 / 18656};
static const double A7[6] = {35.0 / 384, 0.0, 500.0 / 1113, 125.0 / 192, -2187.0 / 6784,
                             11.0 / 84};
static const double BERR[7] = {
    35.0 / 384 - 1951.0 / 21600, 0.0, 500.0 / 1113 - 22642.0 / 50085,
    125.0 / 192 - 451.0 / 720,  -2187.0 / 6784 - -12231.0 / 42400, 11.0 / 84 - 649.0 / 6300,
    -1.0 / 60.0};

/* NaN-propagating max, as jnp.maximum */
static inline double nmax(double m, double x) { return (m > x || m != m) ? m : x; }

/* ---------------------------------------------------------------- spherical pendulum */

/* Eq. (49) (Eq. (56) with the actual m, g, C_D) */
static inline void sph_accel(const double *r, const double *v, double g, double drag_factor,
                             double *a) {
    double r2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
    double v2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    double speed = v2 > 0.0 ? sqrt(v2) : 0.0;
    double ten = (g * r[2] - v2) / r2;
    double drag = -drag_factor * speed; /* drag_factor = C_D S_ref rho0 / (2 m) */
    a[0] = ten * r[0] + drag * v[0];
    a[1] = ten * r[1] + drag * v[1];
    a[2] = -g + ten * r[2] + drag * v[2];
}

/* ---------------------------------------------------------------- triple pendulum */

/* M (Eq. (60)) and Q (Eq. (61)) at (th, w); p = (m1, m2, m3, g); sc1 = (sin th1, cos th1) */
static inline void tri_model(const double *th, const double *w, const double *p, double M[3][3],
                             double Q[3], double *sc1) {
    double m1 = p[0], m2 = p[1], m3 = p[2], g = p[3];
    double s1 = sin(th[0]), c1 = cos(th[0]), s2 = sin(th[1]), c2 = cos(th[1]);
    double s3 = sin(th[2]), c3 = cos(th[2]);
    double c12 = c1 * c2 + s1 * s2, s12 = s1 * c2 - c1 * s2;
    double c13 = c1 * c3 + s1 * s3, s13 = s1 * c3 - c1 * s3;
    double c23 = c2 * c3 + s2 * s3, s23 = s2 * c3 - c2 * s3;
    double m23 = m2 + m3, m123 = m1 + m2 + m3;
    double w1 = w[0] * w[0], w2 = w[1] * w[1], w3 = w[2] * w[2];
    M[0][0] = m123 * TRI_L1 * TRI_L1;
    M[0][1] = M[1][0] = m23 * TRI_L1 * TRI_L2 * c12;
    M[0][2] = M[2][0] = m3 * TRI_L1 * TRI_L3 * c13;
    M[1][1] = m23 * TRI_L2 * TRI_L2;
    M[1][2] = M[2][1] = m3 * TRI_L2 * TRI_L3 * c23;
    M[2][2] = m3 * TRI_L3 * TRI_L3;
    Q[0] = -m23 * TRI_L1 * TRI_L2 * w2 * s12 - m3 * TRI_L1 * TRI_L3 * w3 * s13
           - m123 * g * TRI_L1 * s1;
    Q[1] = m23 * TRI_L1 * TRI_L2 * w1 * s12 - m3 * TRI_L2 * TRI_L3 * w3 * s23
           - m23 * g * TRI_L2 * s2;
    Q[2] = m3 * TRI_L1 * TRI_L3 * w1 * s13 + m3 * TRI_L2 * TRI_L3 * w2 * s23
           - m3 * g * TRI_L3 * s3;
    sc1[0] = s1;
    sc1[1] = c1;
}

/* inverse of a symmetric positive definite 3x3 matrix by its adjugate */
static inline void inv3_sym(double M[3][3], double X[3][3]) {
    double c00 = M[1][1] * M[2][2] - M[1][2] * M[1][2];
    double c01 = M[0][2] * M[1][2] - M[0][1] * M[2][2];
    double c02 = M[0][1] * M[1][2] - M[0][2] * M[1][1];
    double c11 = M[0][0] * M[2][2] - M[0][2] * M[0][2];
    double c12 = M[0][1] * M[0][2] - M[0][0] * M[1][2];
    double c22 = M[0][0] * M[1][1] - M[0][1] * M[0][1];
    double r = 1.0 / (M[0][0] * c00 + M[0][1] * c01 + M[0][2] * c02);
    X[0][0] = c00 * r;
    X[0][1] = X[1][0] = c01 * r;
    X[0][2] = X[2][0] = c02 * r;
    X[1][1] = c11 * r;
    X[1][2] = X[2][1] = c12 * r;
    X[2][2] = c22 * r;
}

static inline void matvec3(double X[3][3], const double *v, double *out) {
    for (int i = 0; i < 3; i++) out[i] = X[i][0] * v[0] + X[i][1] * v[1] + X[i][2] * v[2];
}

/* ---------------------------------------------------------------- controllers */

/* u from e, e', int e and the nominal M^-1 (full, for matrix-smc; NULL: M = m I) */
static inline void control(const Model *md, const double *e, const double *ed, const double *ei,
                           double Minv[3][3], double *u) {
    double s[3], w[3];
    for (int i = 0; i < 3; i++) {
        w[i] = md->b * ed[i] + md->k * e[i];   /* B e' + K e */
        s[i] = ed[i] + md->b * e[i] + md->k * ei[i]; /* Eq. (24) */
    }
    if (md->controller == CTRL_DIAG) {
        for (int i = 0; i < 3; i++) {
            double invD = md->inv_mu[s[i] * w[i] >= 0.0 ? 0 : 1];                 /* Eq. (35) */
            u[i] = -(md->c_s * s[i] + w[i] * invD + md->eta * s[i]) * md->inv_mdiag[i]; /* (34) */
        }
    } else {
        double wmax = nmax(nmax(fabs(w[0]), fabs(w[1])), fabs(w[2]));
        double rho = md->rho0 + md->lam_eps * wmax + md->eta;                /* Eq. (48) */
        double rs[3] = {rho * s[0], rho * s[1], rho * s[2]};
        double v[3];
        if (Minv) {
            matvec3(Minv, rs, v);
        } else {
            for (int i = 0; i < 3; i++) v[i] = rs[i] * md->inv_mdiag[i];
        }
        for (int i = 0; i < 3; i++) u[i] = -v[i];                            /* Eq. (47) */
    }
}

/* ---------------------------------------------------------------- closed loop */

static void rhs_spherical(const Model *md, const double *y, double *dy, Signals *sg) {
    const double *q = y, *qd = y + 3, *qc = y + 6, *qcd = y + 9, *ei = y + 12;
    double m = md->nom[0];
    double a[3], aa[3], Qc[3], e[3], ed[3], u[3];
    sph_accel(q, qd, md->nom[1], md->drag, a);
    /* Eq. (53) */
    double b1 = -2.0 * qd[0] * qd[0] - 2.0 * qd[1] * qd[1]
                - SPH_ALPHA * (2.0 * q[0] * qd[0] + 2.0 * q[1] * qd[1])
                - SPH_BETA * (q[0] * q[0] + q[1] * q[1] - SPH_L * SPH_L / 4.0);
    double b2 = -SPH_ALPHA * qd[2] - SPH_BETA * (q[2] + sqrt(3.0) / 2.0 * SPH_L);
    /* Eq. (54) */
    double kap = (b1 - 2.0 * q[0] * a[0] - 2.0 * q[1] * a[1]) / (2.0 * q[0] * q[0] + 2.0 * q[1] * q[1]);
    Qc[0] = m * q[0] * kap;
    Qc[1] = m * q[1] * kap;
    Qc[2] = m * (b2 - a[2]);
    for (int i = 0; i < 3; i++) {
        e[i] = qc[i] - q[i];
        ed[i] = qcd[i] - qd[i];
    }
    control(md, e, ed, ei, NULL, u);
    sph_accel(qc, qcd, md->act[1], md->drag_a, aa);
    double dq_inf = 0.0;
    for (int i = 0; i < 3; i++) {
        dy[i] = qd[i];
        dy[3 + i] = a[i] + Qc[i] * md->inv_m;                 /* Eq. (7) */
        dy[6 + i] = qcd[i];
        dy[9 + i] = aa[i] + (Qc[i] + m * u[i]) * md->inv_ma;  /* Eq. (16) */
        dy[12 + i] = e[i];
        dy[15 + i] = fabs(u[i]);                         /* Eq. (58) */
        dy[18 + i] = e[i] * e[i];
        sg->dq[i] = (aa[i] - a[i]) + md->dinv * Qc[i];          /* Eq. (55) */
        dq_inf = nmax(dq_inf, fabs(sg->dq[i]));
        sg->e[i] = e[i];
        sg->ed[i] = ed[i];
        sg->u[i] = u[i];
    }
    sg->dq_inf = dq_inf;
}

static void rhs_triple(const Model *md, const double *y, double *dy, Signals *sg) {
    const double *q = y, *qd = y + 3, *qc = y + 6, *qcd = y + 9, *ei = y + 12;
    double M[3][3], Minv[3][3], Q[3], a[3], Ma[3][3], Mainv[3][3], Qa[3], aa[3];
    double e[3], ed[3], u[3], Qu[3], F[3];
    double sc1[2], sc1a[2];
    tri_model(q, qd, md->nom, M, Q, sc1);
    inv3_sym(M, Minv);
    matvec3(Minv, Q, a); /* Eq. (2) */
    /* Eqs. (62)-(64), per unit m1: A = [L1^2 th1', 0, 0] */
    double g = md->nom[3];
    double A0 = TRI_L1 * TRI_L1 * qd[0];
    double E1 = 0.5 * TRI_L1 * TRI_L1 * qd[0] * qd[0] - g * TRI_L1 * sc1[1];
    double alpha = 0.1 * A0 * A0; /* 0.1 ||A||_2^2 */
    double bb = -g * TRI_L1 * sc1[0] * qd[0] - alpha * E1;
    /* Eq. (8) for one row: (A M^-1 A^T)^+ = 1/G, 0 where G vanishes */
    double G = A0 * Minv[0][0] * A0;
    double Gabs = fabs(G);
    double Ginv = (Gabs > fmax(10.0 * DBL_EPSILON * Gabs, DBL_MIN)) ? 1.0 / G : 0.0;
    double Qc0 = A0 * (Ginv * (bb - A0 * a[0]));
    for (int i = 0; i < 3; i++) {
        e[i] = qc[i] - q[i];
        ed[i] = qcd[i] - qd[i];
    }
    control(md, e, ed, ei, Minv, u);
    matvec3(M, u, Qu); /* Q^u = M u */
    tri_model(qc, qcd, md->act, Ma, Qa, sc1a);
    inv3_sym(Ma, Mainv);
    matvec3(Mainv, Qa, aa);
    F[0] = Qc0 + Qu[0];
    F[1] = Qu[1];
    F[2] = Qu[2];
    double dq_inf = 0.0;
    for (int i = 0; i < 3; i++) {
        dy[i] = qd[i];
        dy[3 + i] = a[i] + Minv[i][0] * Qc0;                                          /* Eq. (7) */
        dy[6 + i] = qcd[i];
        dy[9 + i] = aa[i] + (Mainv[i][0] * F[0] + Mainv[i][1] * F[1] + Mainv[i][2] * F[2]); /* (16) */
        dy[12 + i] = e[i];
        dy[15 + i] = fabs(u[i]);
        dy[18 + i] = e[i] * e[i];
        sg->dq[i] = (aa[i] - a[i]) + (Mainv[i][0] - Minv[i][0]) * Qc0; /* Eq. (20) */
        dq_inf = nmax(dq_inf, fabs(sg->dq[i]));
        sg->e[i] = e[i];
        sg->ed[i] = ed[i];
        sg->u[i] = u[i];
    }
    sg->dq_inf = dq_inf;
}

static inline void rhs(const Model *md, const double *y, double *dy, Signals *sg) {
    if (md->system == SYS_SPHERICAL)
        rhs_spherical(md, y, dy, sg);
    else
        rhs_triple(md, y, dy, sg);
}

/* per-draw constants of the right-hand side */
static void prepare(Model *md) {
    md->c_s = md->gamma / (md->eps * md->mu_min);
    md->inv_mu[0] = 1.0 / md->mu_min;
    md->inv_mu[1] = 1.0 / md->mu_max;
    md->rho0 = md->lambda_max * md->gamma / md->eps;
    md->lam_eps = md->lambda_max / md->eps;
    if (md->system == SYS_SPHERICAL) {
        md->inv_m = 1.0 / md->nom[0];
        md->inv_ma = 1.0 / md->act[0];
        md->drag = 0.5 * md->nom[2] * SPH_S_REF * SPH_RHO0 / md->nom[0];
        md->drag_a = 0.5 * md->act[2] * SPH_S_REF * SPH_RHO0 / md->act[0];
        md->dinv = md->inv_ma - md->inv_m;
        for (int i = 0; i < 3; i++) md->inv_mdiag[i] = md->inv_m;
    } else { /* the diagonal of Eq. (60) does not depend on q */
        double m1 = md->nom[0], m2 = md->nom[1], m3 = md->nom[2];
        md->inv_mdiag[0] = 1.0 / ((m1 + m2 + m3) * TRI_L1 * TRI_L1);
        md->inv_mdiag[1] = 1.0 / ((m2 + m3) * TRI_L2 * TRI_L2);
        md->inv_mdiag[2] = 1.0 / (m3 * TRI_L3 * TRI_L3);
    }
}

static void initial_state(const Model *md, double *y) {
    memset(y, 0, NS * sizeof(double));
    if (md->system == SYS_SPHERICAL) { /* Eq. (52) */
        y[0] = SPH_L / sqrt(2.0);
        y[1] = SPH_L / 2.0;
        y[2] = -SPH_L / 2.0;
        y[3] = -sqrt(2.0);
        y[4] = 2.0;
        y[5] = 0.0;
    } else { /* Sect. 4.2 */
        y[0] = 1.0;
        y[3] = 0.01;
    }
    for (int i = 0; i < 6; i++) y[6 + i] = y[i];
}

static void residuals(const Model *md, const double *y, double *out) {
    if (md->system == SYS_SPHERICAL) { /* Eq. (51) */
        out[0] = y[0] * y[0] + y[1] * y[1] - SPH_L * SPH_L / 4.0;
        out[1] = y[2] + sqrt(3.0) / 2.0 * SPH_L;
    } else { /* E_1 / m_1, Eq. (62) */
        out[0] = 0.5 * TRI_L1 * TRI_L1 * y[3] * y[3] - md->nom[3] * TRI_L1 * cos(y[0]);
        out[1] = NAN;
    }
}

/* ---------------------------------------------------------------- monitors */

typedef struct {
    double max_e[3], max_ed[3], max_u[3], tv[3], u_prev[3], dq;
} Monitors;

static inline void monitors_init(Monitors *mo, const Signals *s) {
    for (int i = 0; i < 3; i++) {
        mo->max_e[i] = fabs(s->e[i]);
        mo->max_ed[i] = fabs(s->ed[i]);
        mo->max_u[i] = fabs(s->u[i]);
        mo->tv[i] = 0.0;
        mo->u_prev[i] = s->u[i];
    }
    mo->dq = s->dq_inf;
}

static inline void monitors_update(Monitors *mo, const Signals *s) {
    for (int i = 0; i < 3; i++) {
        mo->max_e[i] = nmax(mo->max_e[i], fabs(s->e[i]));
        mo->max_ed[i] = nmax(mo->max_ed[i], fabs(s->ed[i]));
        mo->max_u[i] = nmax(mo->max_u[i], fabs(s->u[i]));
        mo->tv[i] += fabs(s->u[i] - mo->u_prev[i]);
        mo->u_prev[i] = s->u[i];
    }
    mo->dq = nmax(mo->dq, s->dq_inf);
}

/* ---------------------------------------------------------------- step-interpolant extrema */
/* For the implicit methods (2, 3), whose steps are long against the signals' features, the
 * extrema are taken over each accepted step's cubic Hermite interpolants, as smcjax's adaptive
 * kernel does for its Rosenbrock methods (smcjax.batch.adaptive.hermite_absmax and
 * hermite_rate_absmax): max|e| over the cubic through (e, e') at the ends, max|e'| as the rate
 * of that cubic, max ||delta q''||_inf over the cubic through (delta q'', its rate) — the rate by
 * a forward difference along f (one more right-hand side per accepted step). */

static inline double herm_absmax(double p0, double m0, double p1, double m1, double h) {
    double dp = p0 - p1;
    double a = 6.0 * dp + 3.0 * h * (m0 + m1), b = -6.0 * dp - h * (4.0 * m0 + 2.0 * m1), c = h * m0;
    double best = nmax(fabs(p0), fabs(p1));
    double disc = b * b - 4.0 * a * c;
    if (disc < 0.0 || disc != disc) return best;
    double sq = sqrt(disc), qq = -0.5 * (b + (b >= 0.0 ? sq : -sq));
    double r[2] = {a != 0.0 ? qq / a : (b != 0.0 ? -c / b : 0.0), qq != 0.0 ? c / qq : 0.0};
    for (int i = 0; i < 2; i++) {
        double th = r[i] < 0.0 ? 0.0 : (r[i] > 1.0 ? 1.0 : r[i]);
        double t2 = th * th, t3 = t2 * th;
        double v = (2 * t3 - 3 * t2 + 1) * p0 + (t3 - 2 * t2 + th) * h * m0 + (3 * t2 - 2 * t3) * p1
                   + (t3 - t2) * h * m1;
        best = nmax(best, fabs(v));
    }
    return best;
}

static inline double herm_rate_absmax(double p0, double m0, double p1, double m1, double h) {
    double a = (6.0 * (p0 - p1) + 3.0 * h * (m0 + m1)) / h;
    double b = (6.0 * (p1 - p0) - h * (4.0 * m0 + 2.0 * m1)) / h;
    double th = a == 0.0 ? 0.0 : -b / (2.0 * a);
    th = th < 0.0 ? 0.0 : (th > 1.0 ? 1.0 : th);
    return nmax(nmax(fabs(m0), fabs(m1)), fabs((a * th + b) * th + m0));
}

/* the signals at y and d(delta q'')/dt by a forward difference along f = f(y) */
typedef struct {
    Signals s;
    double ddq[3];
} Edge;

static void edge_at(const Model *md, const double *y, const double *f, const Signals *sg, Edge *ed) {
    double yt[NS], ft[NS], ny = 1.0, nf = 0.0;
    Signals st;
    for (int j = 0; j < NDYN; j++) {
        ny = fmax(ny, fabs(y[j]));
        nf = fmax(nf, fabs(f[j]));
    }
    ed->s = *sg;
    if (!(nf > 0.0) || !isfinite(nf)) {
        for (int i = 0; i < 3; i++) ed->ddq[i] = 0.0;
        return;
    }
    double d = sqrt(DBL_EPSILON) * ny / nf;
    for (int j = 0; j < NS; j++) yt[j] = y[j] + d * f[j];
    rhs(md, yt, ft, &st);
    for (int i = 0; i < 3; i++) ed->ddq[i] = (st.dq[i] - sg->dq[i]) / d;
}

static inline void monitors_update_hermite(Monitors *mo, const Edge *a, const Edge *b, double h) {
    monitors_update(mo, &b->s);
    double dq = 0.0;
    for (int i = 0; i < 3; i++) {
        mo->max_e[i] = nmax(mo->max_e[i], herm_absmax(a->s.e[i], a->s.ed[i], b->s.e[i], b->s.ed[i], h));
        mo->max_ed[i] = nmax(mo->max_ed[i], herm_rate_absmax(a->s.e[i], a->s.ed[i], b->s.e[i], b->s.ed[i], h));
        dq = nmax(dq, herm_absmax(a->s.dq[i], a->ddq[i], b->s.dq[i], b->ddq[i], h));
    }
    mo->dq = nmax(mo->dq, dq);
}

/* ---------------------------------------------------------------- Dormand-Prince 5(4) */

/* stages 2..7 of one step of size h from y (k[0] = f(y) given); y1 = the 5th-order solution,
 * k[6] = f(y1), sg = the signals at y1 */
static inline void dp5_stages(const Model *md, const double *y, double h, double k[7][NS],
                              double *y1, Signals *sg) {
    double yt[NS];
    Signals tmp;
    for (int j = 0; j < NS; j++) yt[j] = y[j] + h * (A2[0] * k[0][j]);
    rhs(md, yt, k[1], &tmp);
    for (int j = 0; j < NS; j++) yt[j] = y[j] + h * (A3[0] * k[0][j] + A3[1] * k[1][j]);
    rhs(md, yt, k[2], &tmp);
    for (int j = 0; j < NS; j++)
        yt[j] = y[j] + h * (A4[0] * k[0][j] + A4[1] * k[1][j] + A4[2] * k[2][j]);
    rhs(md, yt, k[3], &tmp);
    for (int j = 0; j < NS; j++)
        yt[j] = y[j] + h * (A5[0] * k[0][j] + A5[1] * k[1][j] + A5[2] * k[2][j] + A5[3] * k[3][j]);
    rhs(md, yt, k[4], &tmp);
    for (int j = 0; j < NS; j++)
        yt[j] = y[j] + h * (A6[0] * k[0][j] + A6[1] * k[1][j] + A6[2] * k[2][j] + A6[3] * k[3][j]
                            + A6[4] * k[4][j]);
    rhs(md, yt, k[5], &tmp);
    for (int j = 0; j < NS; j++)
        y1[j] = y[j] + h * (A7[0] * k[0][j] + A7[2] * k[2][j] + A7[3] * k[3][j] + A7[4] * k[4][j]
                            + A7[5] * k[5][j]);
    rhs(md, y1, k[6], sg);
}

static void write_metrics(const Model *md, const double *y, const Monitors *mo, double *out) {
    for (int i = 0; i < 3; i++) {
        out[O_MAX_E + i] = mo->max_e[i];
        out[O_MAX_ED + i] = mo->max_ed[i];
        out[O_DE + i] = y[15 + i];
        out[O_MAX_U + i] = mo->max_u[i];
        out[O_TV + i] = mo->tv[i];
        out[O_ISE + i] = y[18 + i];
        out[O_FINAL_E + i] = fabs(y[6 + i] - y[i]);
    }
    out[O_DQ] = mo->dq;
    residuals(md, y, out + O_RESID);
}

/* fixed step: n steps on t_k = k h, the last one ending at t1 */
static void run_fixed(const Model *md, double t1, double h, int64_t n, double *out) {
    double y[NS], y1[NS], k[7][NS];
    Signals sg;
    Monitors mo;
    initial_state(md, y);
    rhs(md, y, k[0], &sg);
    monitors_init(&mo, &sg);
    for (int64_t step = 0; step < n; step++) {
        double tk = (double)step * h;
        double tn = (step == n - 1) ? t1 : (double)(step + 1) * h;
        dp5_stages(md, y, tn - tk, k, y1, &sg);
        memcpy(y, y1, sizeof y);
        memcpy(k[0], k[6], sizeof k[0]); /* FSAL */
        monitors_update(&mo, &sg);
    }
    write_metrics(md, y, &mo, out);
    out[O_STEPS] = out[O_ACCEPTED] = (double)n;
    out[O_REJECTED] = 0.0;
    out[O_STATUS] = STATUS_OK;
}

static inline double rms_dyn(const double *x, const double *scale) {
    double acc = 0.0;
    for (int j = 0; j < NDYN; j++) {
        double r = x[j] / scale[j];
        acc += r * r;
    }
    return sqrt(acc) / sqrt((double)NDYN);
}

/* diffrax's _select_initial_step (Hairer, Norsett & Wanner, II.4), error order 5 */
static double initial_step(const Model *md, const double *y0, const double *f0, double rtol,
                           double atol) {
    double scale[NS], y1[NS], f1[NS], df[NS];
    Signals tmp;
    for (int j = 0; j < NS; j++) scale[j] = atol + fabs(y0[j]) * rtol;
    double d0 = rms_dyn(y0, scale), d1 = rms_dyn(f0, scale);
    double h0 = (d0 < 1e-5 || d1 < 1e-5) ? 1e-6 : 0.01 * (d0 / d1);
    for (int j = 0; j < NS; j++) y1[j] = y0[j] + h0 * f0[j];
    rhs(md, y1, f1, &tmp);
    for (int j = 0; j < NS; j++) df[j] = f1[j] - f0[j];
    double d2 = rms_dyn(df, scale) / h0;
    double dmax = fmax(d1, d2);
    double h1 = dmax <= 1e-15 ? fmax(1e-6, h0 * 1e-3) : pow(0.01 / dmax, 1.0 / 5.0);
    return fmin(100.0 * h0, h1);
}

static void run_adaptive(const Model *md, double t1, double dt0, double rtol, double atol,
                         int64_t max_steps, double *out) {
    double y[NS], y1[NS], k[7][NS], ratio[NDYN];
    Signals sg, sg1;
    Monitors mo;
    initial_state(md, y);
    rhs(md, y, k[0], &sg);
    monitors_init(&mo, &sg);
    double t1_floor = t1; /* t1 - 100 ulp: a step ending beyond it is clipped to t1 */
    for (int i = 0; i < 100; i++) t1_floor = nextafter(t1_floor, -INFINITY);
    double tprev = 0.0;
    double tnext = tprev + (dt0 > 0.0 ? dt0 : initial_step(md, y, k[0], rtol, atol));
    tnext = fmin(tnext, t1);
    int64_t steps = 0, accepted = 0;
    int status = STATUS_OK;
    while (tprev < t1) {
        if (steps >= max_steps) {
            status = STATUS_MAX_STEPS;
            break;
        }
        double h = tnext - tprev;
        if (!(h > 0.0) || !isfinite(h)) {
            status = STATUS_NONFINITE;
            break;
        }
        dp5_stages(md, y, h, k, y1, &sg1);
        /* scaled error, RMS over the 15 dynamic states (a NaN y1 block falls back to y0) */
        for (int blk = 0; blk < NDYN; blk += 3) {
            int nan = isnan(y1[blk]) || isnan(y1[blk + 1]) || isnan(y1[blk + 2]);
            for (int j = blk; j < blk + 3; j++) {
                double err = h * (BERR[0] * k[0][j] + BERR[2] * k[2][j] + BERR[3] * k[3][j]
                                  + BERR[4] * k[4][j] + BERR[5] * k[5][j] + BERR[6] * k[6][j]);
                if (isnan(err)) err = INFINITY;
                double yc = nan ? y[j] : y1[j];
                ratio[j] = err / (atol + fmax(fabs(y[j]), fabs(yc)) * rtol);
            }
        }
        double acc = 0.0;
        for (int j = 0; j < NDYN; j++) acc += ratio[j] * ratio[j];
        double scaled = sqrt(acc) / sqrt((double)NDYN);
        int keep = scaled < 1.0;
        double factor = 0.9 * pow(1.0 / scaled, 1.0 / 5.0);
        double fmin_ = keep ? 1.0 : 0.2, fmax_ = keep ? 10.0 : 0.9;
        factor = factor != factor ? factor : (factor < fmin_ ? fmin_ : (factor > fmax_ ? fmax_ : factor));
        double dt = h * factor;
        double next_t0 = keep ? tnext : tprev;
        double next_t1 = next_t0 + dt;
        steps++;
        if (keep) {
            accepted++;
            memcpy(y, y1, sizeof y);
            memcpy(k[0], k[6], sizeof k[0]); /* FSAL */
            monitors_update(&mo, &sg1);
        }
        tprev = fmin(next_t0, t1);
        tnext = next_t1 > t1_floor ? (keep ? t1 : tprev + 0.5 * (t1 - tprev)) : next_t1;
    }
    write_metrics(md, y, &mo, out);
    out[O_STEPS] = (double)steps;
    out[O_ACCEPTED] = (double)accepted;
    out[O_REJECTED] = (double)(steps - accepted);
    out[O_STATUS] = status;
}

/* ---------------------------------------------------------------- Rodas5P (method 2) */

/* Rodas5P (Steinebach 2023) in the W-transformed form of smcjax.batch.rosenbrock (the test
 * tests/test_c_peers.py checks these against smcjax's RODAS5P tableau):
 *   W = I/(h gamma) - J,  k_i = W^-1 (f(y + sum_j a_ij k_j) + sum_j C_ij k_j / h),
 *   y1 = y + sum_i b_i k_i,  err = sum_i e_i k_i   (both paper systems are autonomous:
 *   df/dt = 0, so the d_i h df/dt terms vanish).  The quadratures (Delta E, int e^2, whose
 *   derivatives depend on the dynamic states only) take k^q_i = h gamma (r^q_i + J_q k_i). */
#define RS 8
static const double RG = 0.21193756319429014;
static const double RA[RS][RS] = {{0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {2.849394379747939, 0.45842242204463923, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {-6.954028509809101, 2.489845061869568, -10.358996098473584, 0.0, 0.0, 0.0, 0.0, 0.0},
    {2.8029986275628964, 0.5072464736228206, -0.3988312541770524, -0.04721187230404641, 0.0, 0.0, 0.0, 0.0},
    {-7.502846399306121, 2.561846144803919, -11.627539656261098, -0.18268767659942256, 0.030198172008377946, 0.0, 0.0, 0.0},
    {-7.502846399306121, 2.561846144803919, -11.627539656261098, -0.18268767659942256, 0.030198172008377946, 1.0, 0.0, 0.0},
    {-7.502846399306121, 2.561846144803919, -11.627539656261098, -0.18268767659942256, 0.030198172008377946, 1.0, 1.0, 0.0}};
static const double RC[RS][RS] = {{0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {-14.155112264123755, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {-17.97296035885952, -2.859693295451294, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {147.12150275711716, -1.41221402718213, 71.68940251302358, 0.0, 0.0, 0.0, 0.0, 0.0},
    {165.43517024871676, -0.4592823456491126, 42.90938336958603, -5.961986721573306, 0.0, 0.0, 0.0, 0.0},
    {24.854864614690072, -3.0009227002832186, 47.4931110020768, 5.5814197821558125, -0.6610691825249471, 0.0, 0.0, 0.0},
    {30.91273214028599, -3.1208243349937974, 77.79954646070892, 34.28646028294783, -19.097331116725623, -28.087943162872662, 0.0, 0.0},
    {37.80277123390563, -3.2571969029072276, 112.26918849496327, 66.9347231244047, -40.06618937091002, -54.66780262877968, -9.48861652309627, 0.0}};
static const double RB[RS] = {-7.502846399306121, 2.561846144803919, -11.627539656261098, -0.18268767659942256, 0.030198172008377946, 1.0, 1.0, 1.0};
static const double RE[RS] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0};

/* J = d f / d y_dyn (all NS rows, the NDYN dynamic columns) by forward differences at (y, f) */
static void fd_jacobian(const Model *md, const double *y, const double *f, const Signals *sg,
                        double J[NS][NDYN]) {
    double yt[NS], ft[NS];
    Signals tmp;
    memcpy(yt, y, sizeof yt);
    for (int j = 0; j < NDYN; j++) {
        double d = sqrt(DBL_EPSILON) * fmax(fabs(y[j]), 1e-3);
        yt[j] = y[j] + d;
        d = yt[j] - y[j];
        rhs(md, yt, ft, &tmp);
        for (int i = 0; i < NDYN; i++) J[i][j] = (ft[i] - f[i]) / d;
        /* the Delta E rows as sign(u_i) du_i (the difference of u, not of |u|: a small u_i would
         * put the kink of |u_i| inside the difference) */
        for (int i = 0; i < 3; i++)
            J[15 + i][j] = (sg->u[i] > 0.0 ? 1.0 : (sg->u[i] < 0.0 ? -1.0 : 0.0)) * (tmp.u[i] - sg->u[i]) / d;
        yt[j] = y[j];
    }
    /* the int e^2 rows exactly (d e_i^2 = 2 e_i (d q_c,i - d q_i)): e is a small difference of
     * O(1) states, and a forward difference of e^2 would be off by ~d / e (~1e-3 relative) */
    for (int i = 0; i < 3; i++) {
        double e = y[6 + i] - y[i];
        for (int j = 0; j < NDYN; j++) J[18 + i][j] = 0.0;
        J[18 + i][6 + i] = 2.0 * e;
        J[18 + i][i] = -2.0 * e;
    }
}

/* LU with partial pivoting of the NDYN x NDYN matrix W in place; 0 if singular */
static int lu_factor(double W[NDYN][NDYN], int piv[NDYN]) {
    for (int c = 0; c < NDYN; c++) {
        int p = c;
        for (int r = c + 1; r < NDYN; r++)
            if (fabs(W[r][c]) > fabs(W[p][c])) p = r;
        piv[c] = p;
        if (W[p][c] == 0.0 || W[p][c] != W[p][c]) return 0;
        if (p != c)
            for (int j = 0; j < NDYN; j++) {
                double t = W[c][j];
                W[c][j] = W[p][j];
                W[p][j] = t;
            }
        double inv = 1.0 / W[c][c];
        for (int r = c + 1; r < NDYN; r++) {
            double l = W[r][c] * inv;
            W[r][c] = l;
            for (int j = c + 1; j < NDYN; j++) W[r][j] -= l * W[c][j];
        }
    }
    return 1;
}

static void lu_solve(double W[NDYN][NDYN], const int piv[NDYN], double *x) {
    for (int c = 0; c < NDYN; c++) {
        double t = x[piv[c]];
        x[piv[c]] = x[c];
        x[c] = t;
    }
    for (int r = 1; r < NDYN; r++)
        for (int j = 0; j < r; j++) x[r] -= W[r][j] * x[j];
    for (int r = NDYN - 1; r >= 0; r--) {
        for (int j = r + 1; j < NDYN; j++) x[r] -= W[r][j] * x[j];
        x[r] /= W[r][r];
    }
}

/* one Rodas5P step of size h from (y, f0 = f(y), J = df/dy): y1 and the error (dynamic states);
 * 0 when W is singular */
static int rodas_step(const Model *md, const double *y, const double *f0, double J[NS][NDYN],
                      double h, double *y1, double *err) {
    double W[NDYN][NDYN], k[RS][NS], yt[NS], ft[NS];
    int piv[NDYN];
    Signals tmp;
    double hg = h * RG;
    for (int i = 0; i < NDYN; i++)
        for (int j = 0; j < NDYN; j++) W[i][j] = (i == j ? 1.0 / hg : 0.0) - J[i][j];
    if (!lu_factor(W, piv)) return 0;
    for (int s = 0; s < RS; s++) {
        const double *fs = f0;
        if (s > 0) {
            for (int j = 0; j < NS; j++) {
                double acc = y[j];
                for (int r = 0; r < s; r++) acc += RA[s][r] * k[r][j];
                yt[j] = acc;
            }
            rhs(md, yt, ft, &tmp);
            fs = ft;
        }
        for (int j = 0; j < NS; j++) {
            double acc = fs[j];
            for (int r = 0; r < s; r++) acc += RC[s][r] * k[r][j] / h;
            k[s][j] = acc;
        }
        lu_solve(W, piv, k[s]);
        for (int j = NDYN; j < NS; j++) {
            double acc = k[s][j];
            for (int c = 0; c < NDYN; c++) acc += J[j][c] * k[s][c];
            k[s][j] = hg * acc;
        }
    }
    for (int j = 0; j < NS; j++) {
        double acc = y[j];
        for (int s = 0; s < RS; s++) acc += RB[s] * k[s][j];
        y1[j] = acc;
    }
    for (int j = 0; j < NDYN; j++) {
        double acc = 0.0;
        for (int s = 0; s < RS; s++) acc += RE[s] * k[s][j];
        err[j] = acc;
    }
    return 1;
}

/* scaled error RMS over the dynamic states (a NaN y1 block falls back to y0; a NaN error is inf) */
static double scaled_error(const double *y, const double *y1, const double *err, double rtol,
                           double atol) {
    double acc = 0.0;
    for (int blk = 0; blk < NDYN; blk += 3) {
        int nan = isnan(y1[blk]) || isnan(y1[blk + 1]) || isnan(y1[blk + 2]);
        for (int j = blk; j < blk + 3; j++) {
            double e = isnan(err[j]) ? INFINITY : err[j];
            double yc = nan ? y[j] : y1[j];
            double r = e / (atol + fmax(fabs(y[j]), fabs(yc)) * rtol);
            acc += r * r;
        }
    }
    return sqrt(acc) / sqrt((double)NDYN);
}

/* adaptive Rodas5P with the controller of run_adaptive (error order 5); the first step: dt0, or
 * the Hairer-Wanner estimate with y'' = J f0 (as smcjax.batch.stepping.initial_step);
 * the Jacobian is formed once per accepted step, at its end */
static void run_rodas(const Model *md, double t1, double dt0, double rtol, double atol,
                      int64_t max_steps, double *out) {
    double y[NS], y1[NS], f[NS], f1[NS], err[NDYN];
    double J[NS][NDYN];
    Signals sg, sg1;
    Monitors mo;
    Edge e0, e1;
    initial_state(md, y);
    rhs(md, y, f, &sg);
    monitors_init(&mo, &sg);
    edge_at(md, y, f, &sg, &e0);
    fd_jacobian(md, y, f, &sg, J);
    double t1_floor = t1;
    for (int i = 0; i < 100; i++) t1_floor = nextafter(t1_floor, -INFINITY);
    double h0 = dt0;
    if (!(dt0 > 0.0)) {
        double scale[NS], ydd[NDYN];
        for (int j = 0; j < NS; j++) scale[j] = atol + fabs(y[j]) * rtol;
        for (int i = 0; i < NDYN; i++) {
            double acc = 0.0;
            for (int j = 0; j < NDYN; j++) acc += J[i][j] * f[j];
            ydd[i] = acc;
        }
        double d0 = rms_dyn(y, scale), d1 = rms_dyn(f, scale), d2 = rms_dyn(ydd, scale);
        double hh = (d0 < 1e-5 || d1 < 1e-5) ? 1e-6 : 0.01 * (d0 / d1);
        double dmax = fmax(d1, d2);
        double hb = dmax <= 1e-15 ? fmax(1e-6, hh * 1e-3) : pow(0.01 / dmax, 1.0 / 5.0);
        h0 = fmin(100.0 * hh, hb);
    }
    double tprev = 0.0, tnext = fmin(tprev + h0, t1);
    int64_t steps = 0, accepted = 0;
    int status = STATUS_OK;
    while (tprev < t1) {
        if (steps >= max_steps) {
            status = STATUS_MAX_STEPS;
            break;
        }
        double h = tnext - tprev;
        if (!(h > 0.0) || !isfinite(h) || !rodas_step(md, y, f, J, h, y1, err)) {
            status = STATUS_NONFINITE;
            break;
        }
        double scaled = scaled_error(y, y1, err, rtol, atol);
        int keep = scaled < 1.0;
        double factor = 0.9 * pow(1.0 / scaled, 1.0 / 5.0);
        double fmin_ = keep ? 1.0 : 0.2, fmax_ = keep ? 10.0 : 0.9;
        factor = factor != factor ? factor : (factor < fmin_ ? fmin_ : (factor > fmax_ ? fmax_ : factor));
        double next_t0 = keep ? tnext : tprev;
        double next_t1 = next_t0 + h * factor;
        steps++;
        if (keep) {
            accepted++;
            memcpy(y, y1, sizeof y);
            rhs(md, y, f1, &sg1);
            memcpy(f, f1, sizeof f);
            edge_at(md, y, f, &sg1, &e1);
            monitors_update_hermite(&mo, &e0, &e1, h);
            e0 = e1;
            int finite = 1;
            for (int j = 0; j < NDYN; j++) finite &= isfinite(y[j]) && isfinite(f[j]);
            if (!finite) {
                status = STATUS_NONFINITE;
                break;
            }
            fd_jacobian(md, y, f, &sg1, J);
        }
        tprev = fmin(next_t0, t1);
        tnext = next_t1 > t1_floor ? (keep ? t1 : tprev + 0.5 * (t1 - tprev)) : next_t1;
    }
    write_metrics(md, y, &mo, out);
    out[O_STEPS] = (double)steps;
    out[O_ACCEPTED] = (double)accepted;
    out[O_REJECTED] = (double)(steps - accepted);
    out[O_STATUS] = status;
}

/* ---------------------------------------------------------------- CVODE BDF (method 3) */
#ifdef WITH_CVODE
#include <cvodes/cvodes.h>
#include <nvector/nvector_serial.h>
#include <sunlinsol/sunlinsol_dense.h>
#include <sunmatrix/sunmatrix_dense.h>

/* CVODES, variable-order BDF (orders 1-5) with Newton iterations on a dense direct solver and
 * CVODE's difference-quotient Jacobian; the NDYN dynamic states are the ODE (error-controlled at
 * rtol, atol), Delta E and int e^2 its quadratures (CVodeQuadInit, not error-controlled, as in
 * the other methods).  One internal step at a time (CV_ONE_STEP, stop time t1): the monitors
 * are updated from the signals at each step's end. */
static int cv_full(const Model *md, N_Vector y, double *full, double *dy, Signals *sg) {
    const double *yd = N_VGetArrayPointer(y);
    memcpy(full, yd, NDYN * sizeof(double));
    for (int j = NDYN; j < NS; j++) full[j] = 0.0; /* the quadratures do not enter f */
    rhs(md, full, dy, sg);
    return 0;
}

static int cv_f(sunrealtype t, N_Vector y, N_Vector ydot, void *ud) {
    (void)t;
    double full[NS], dy[NS];
    Signals sg;
    cv_full((const Model *)ud, y, full, dy, &sg);
    memcpy(N_VGetArrayPointer(ydot), dy, NDYN * sizeof(double));
    for (int j = 0; j < NDYN; j++)
        if (!isfinite(dy[j])) return 1; /* recoverable: CVODE retries with a smaller step */
    return 0;
}

static int cv_fq(sunrealtype t, N_Vector y, N_Vector qdot, void *ud) {
    (void)t;
    double full[NS], dy[NS];
    Signals sg;
    cv_full((const Model *)ud, y, full, dy, &sg);
    memcpy(N_VGetArrayPointer(qdot), dy + NDYN, (NS - NDYN) * sizeof(double));
    return 0;
}

static void run_cvode(const Model *md, double t1, double dt0, double rtol, double atol,
                      int64_t max_steps, double *out) {
    SUNContext ctx;
    double y[NS], dy[NS];
    Signals sg;
    Monitors mo;
    int status = STATUS_OK;
    initial_state(md, y);
    rhs(md, y, dy, &sg);
    monitors_init(&mo, &sg);
    SUNContext_Create(NULL, &ctx);
    N_Vector v = N_VNew_Serial(NDYN, ctx), vq = N_VNew_Serial(NS - NDYN, ctx);
    memcpy(N_VGetArrayPointer(v), y, NDYN * sizeof(double));
    N_VConst(0.0, vq);
    void *mem = CVodeCreate(CV_BDF, ctx);
    SUNMatrix A = SUNDenseMatrix(NDYN, NDYN, ctx);
    SUNLinearSolver LS = SUNLinSol_Dense(v, A, ctx);
    CVodeInit(mem, cv_f, 0.0, v);
    CVodeSStolerances(mem, rtol, atol);
    CVodeSetUserData(mem, (void *)md);
    CVodeSetLinearSolver(mem, LS, A);
    CVodeSetMaxNumSteps(mem, (long)max_steps);
    CVodeSetStopTime(mem, t1);
    if (dt0 > 0.0) CVodeSetInitStep(mem, dt0);
    CVodeQuadInit(mem, cv_fq, vq);
    Edge e0, e1;
    edge_at(md, y, dy, &sg, &e0);
    double t = 0.0, tprev = 0.0;
    while (t < t1) {
        int flag = CVode(mem, t1, v, &t, CV_ONE_STEP);
        if (flag < 0) {
            status = flag == CV_TOO_MUCH_WORK ? STATUS_MAX_STEPS : STATUS_NONFINITE;
            break;
        }
        double full[NS];
        cv_full(md, v, full, dy, &sg);
        edge_at(md, full, dy, &sg, &e1);
        monitors_update_hermite(&mo, &e0, &e1, t - tprev);
        e0 = e1;
        tprev = t;
    }
    CVodeGetQuad(mem, &t, vq);
    memcpy(y, N_VGetArrayPointer(v), NDYN * sizeof(double));
    memcpy(y + NDYN, N_VGetArrayPointer(vq), (NS - NDYN) * sizeof(double));
    long nst = 0, netf = 0, nni = 0;
    CVodeGetNumSteps(mem, &nst);
    CVodeGetNumErrTestFails(mem, &netf);
    CVodeGetNumNonlinSolvConvFails(mem, &nni);
    write_metrics(md, y, &mo, out);
    out[O_STEPS] = (double)(nst + netf + nni);
    out[O_ACCEPTED] = (double)nst;
    out[O_REJECTED] = (double)(netf + nni);
    out[O_STATUS] = status;
    N_VDestroy(v);
    N_VDestroy(vq);
    CVodeFree(&mem);
    SUNLinSolFree(LS);
    SUNMatDestroy(A);
    SUNContext_Free(&ctx);
}
#endif

/* ---------------------------------------------------------------- driver */

static double clock_s(clockid_t id) {
    struct timespec ts;
    clock_gettime(id, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int fail(const char *msg) {
    fprintf(stderr, "closed_loop: %s\n", msg);
    return 2;
}

int main(int argc, char **argv) {
    if (argc != 5) return fail("usage: closed_loop INPUT OUTPUT START COUNT");
    int64_t start = atoll(argv[3]), count = atoll(argv[4]);
    FILE *f = fopen(argv[1], "rb");
    if (!f) return fail("cannot open INPUT");
    int64_t hdr[8];
    double par[4 + 4 + 8];
    if (fread(hdr, sizeof(int64_t), 8, f) != 8 || hdr[0] != 0x534D43504545LL || hdr[1] != 1)
        return fail("INPUT: bad header");
    if (fread(par, sizeof(double), 16, f) != 16) return fail("INPUT: short parameters");
    int64_t n_draws = hdr[5], max_steps = hdr[6], n_fixed = hdr[7];
    if (start < 0 || count < 0 || start + count > n_draws) return fail("START/COUNT out of range");
    double *act = malloc((size_t)(4 * n_draws) * sizeof(double));
    double *res = calloc((size_t)(NOUT * (count > 0 ? count : 1)), sizeof(double));
    if (!act || !res) return fail("out of memory");
    if (fread(act, sizeof(double), (size_t)(4 * n_draws), f) != (size_t)(4 * n_draws))
        return fail("INPUT: short draws");
    fclose(f);
    Model md;
    md.system = (int)hdr[2];
    md.controller = (int)hdr[3];
    if (md.system != SYS_SPHERICAL && md.system != SYS_TRIPLE) return fail("unknown system");
    if (md.controller != CTRL_DIAG && md.controller != CTRL_MATRIX) return fail("unknown controller");
    int method = (int)hdr[4];
    if (method < METHOD_FIXED || method > METHOD_CVODE) return fail("unknown method");
#ifndef WITH_CVODE
    if (method == METHOD_CVODE) return fail("built without CVODE (-DWITH_CVODE)");
#endif
    double t1 = par[0], dt = par[1], rtol = par[2], atol = par[3];
    memcpy(md.nom, par + 4, sizeof md.nom);
    const double *gains = par + 8;
    md.b = gains[0];
    md.k = gains[1];
    md.gamma = gains[2];
    md.eps = gains[3];
    md.mu_min = gains[4];
    md.mu_max = gains[5];
    md.lambda_max = gains[6];
    md.eta = gains[7];
    for (int64_t i = 0; i < count; i++) {
        double *out = res + NOUT * i;
        memcpy(md.act, act + 4 * (start + i), sizeof md.act);
        prepare(&md);
        double t = clock_s(CLOCK_MONOTONIC), c = clock_s(CLOCK_PROCESS_CPUTIME_ID);
        if (method == METHOD_DP5)
            run_adaptive(&md, t1, dt, rtol, atol, max_steps, out);
        else if (method == METHOD_RODAS5P)
            run_rodas(&md, t1, dt, rtol, atol, max_steps, out);
#ifdef WITH_CVODE
        else if (method == METHOD_CVODE)
            run_cvode(&md, t1, dt, rtol, atol, max_steps, out);
#endif
        else
            run_fixed(&md, t1, dt, n_fixed, out);
        out[O_SECONDS] = clock_s(CLOCK_MONOTONIC) - t;
        out[O_CPU_SECONDS] = clock_s(CLOCK_PROCESS_CPUTIME_ID) - c;
    }
    FILE *o = fopen(argv[2], "wb");
    if (!o) return fail("cannot open OUTPUT");
    if (count > 0 && fwrite(res, sizeof(double), (size_t)(NOUT * count), o) != (size_t)(NOUT * count))
        return fail("cannot write OUTPUT");
    fclose(o);
    free(act);
    free(res);
    return 0;
}
