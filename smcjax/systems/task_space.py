"""Task-space trajectory requirements of an MJCF robot: a site or body following r(t).

The requirement (Eq. (3)) is holonomic,

    φ(q, t) = P [p(q) − r(t)] = 0                        (position; P selects task axes)
    φ_R(q, t) = ½ vee(R_d(t)ᵀ R(q) − R(q)ᵀ R_d(t)) = 0    (orientation, optional)

with p(q), R(q) the world position and rotation of the site or body from MJX's forward
kinematics, and it is stabilised by Eq. (10): :class:`~smcjax.model.constraints.HolonomicConstraint`
derives ``A = ∂φ/∂q`` and ``b`` of Eq. (12a) by autodiff, as for every constraint.  When the arm
has more joints than the task has rows (a 6- or 7-joint arm and a 3-D position), the FECM's
force Q^c = Aᵀ(A M⁻¹ Aᵀ)⁺(b − A a) of Eq. (8) is the minimum-M⁻¹-norm one of Eq. (6): no extra
redundancy resolution is needed.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from smcjax.errors import ConfigError
from smcjax.model.constraints import Gain, HolonomicConstraint
from smcjax.model.problem import CHECK_COMPILER_OPTIONS
from smcjax.systems.mjcf import HINGE, MjcfSystem
from smcjax.systems.rigid_body import quat_to_mat, rodrigues

AXES = "xyz"


class Circle(eqx.Module):
    """r(t) = c + ρ [cos(ωt + θ₀) u + sin(ωt + θ₀) v], ω = 2π / period (u ⟂ v unit vectors)."""

    center: Array = eqx.field(converter=jnp.asarray)
    radius: float
    period: float
    u: Array = eqx.field(converter=jnp.asarray)
    v: Array = eqx.field(converter=jnp.asarray)
    phase: float = 0.0

    def __check_init__(self):
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ConfigError(f"Circle: radius must be > 0 (m), got {self.radius}")
        if not (np.isfinite(self.period) and self.period > 0):
            raise ConfigError(f"Circle: period must be > 0 (s), got {self.period}")

    @classmethod
    def through(cls, start, radius: float, period: float, plane: Sequence) -> Circle:
        """The circle in the plane spanned by ``plane = (u, v)`` that starts (t = 0) at ``start``.

        ``u`` points from the centre to the start; ``v`` is made orthogonal to it (Gram–Schmidt).
        """
        u, v = _orthonormal_pair(plane)
        start = jnp.asarray(start, dtype=float)
        return cls(center=start - radius * u, radius=float(radius), period=float(period), u=u, v=v)

    def __call__(self, t):
        w = 2 * jnp.pi / self.period
        angle = w * t + self.phase
        return self.center + self.radius * (jnp.cos(angle) * self.u + jnp.sin(angle) * self.v)


def _orthonormal_pair(plane) -> tuple[Array, Array]:
    u, v = (np.asarray(x, dtype=float) for x in plane)
    if u.shape != (3,) or v.shape != (3,):
        raise ConfigError(f"circle plane: give two 3-vectors (u, v), got shapes {u.shape}, {v.shape}")
    nu = np.linalg.norm(u)
    v = v - (v @ u) / max(nu**2, 1e-300) * u
    nv = np.linalg.norm(v)
    if not (nu > 0 and nv > 1e-9 * max(nu, 1.0)):
        raise ConfigError("circle plane: u and v must be non-zero and not parallel")
    return jnp.asarray(u / nu), jnp.asarray(v / nv)


def _as_tuple(a) -> tuple[float, ...]:
    return tuple(float(x) for x in np.asarray(a, dtype=float).ravel())


class KinematicChain(eqx.Module):
    """World pose of one site or body of an :class:`MjcfSystem` as a chain of rigid transforms.

    The chain from the world to the point's body, as MuJoCo's ``mj_kinematics`` composes it: per
    body the constant offset (pos, quat) from its parent, then each of its joints — a hinge turns
    the frame by q − qpos0 about its axis through its anchor, a slide shifts it by q − qpos0 along
    its axis — and finally the site's offset.  Locked joints enter with their reference value.
    Only the bodies on the path are computed, with constants folded in, so A and b of Eq. (12a)
    (second derivatives of the pose) stay small to compile; :func:`check_chain` compares it with
    ``mjx.kinematics``.
    """

    #: ("offset", pos(3), R(9)) or ("hinge" | "slide", k, axis(3), anchor(3), shift): coordinate q[k] − shift,
    #: or the constant shift when k = −1 (a locked joint)
    steps: tuple = eqx.field(static=True)
    point: str = eqx.field(static=True)

    @classmethod
    def of(cls, system: MjcfSystem, point: str) -> KinematicChain:
        """The chain of ``point`` (a site or body name) of ``system`` (concrete arrays)."""
        kind, i = system.point_index(point)
        m = system.model
        parent, body_pos, body_quat = (np.asarray(x) for x in (m.body_parentid, m.body_pos, m.body_quat))
        jnt_body, jnt_type, jnt_axis, jnt_pos, jnt_adr = (
            np.asarray(x) for x in (m.jnt_bodyid, m.jnt_type, m.jnt_axis, m.jnt_pos, m.jnt_qposadr))
        qpos0, qref = np.asarray(m.qpos0), np.asarray(system.qpos_ref)
        body = int(np.asarray(m.site_bodyid)[i]) if kind == "site" else i
        path = []
        while body > 0:
            path.append(body)
            body = int(parent[body])
        chosen = {adr: k for k, adr in enumerate(system.qpos_index)}
        steps = []
        for b in reversed(path):
            steps.append(("offset", _as_tuple(body_pos[b]), _as_tuple(quat_to_mat(body_quat[b]))))
            for j in np.flatnonzero(jnt_body == b):
                adr = int(jnt_adr[j])
                k = chosen.get(adr, -1)  # -1: a locked joint, held at its reference value
                shift = float(qpos0[adr]) if k >= 0 else float(qref[adr] - qpos0[adr])
                name = "hinge" if int(jnt_type[j]) == HINGE else "slide"
                steps.append((name, k, _as_tuple(jnt_axis[j]), _as_tuple(jnt_pos[j]), shift))
        if kind == "site":
            steps.append(("offset", _as_tuple(np.asarray(m.site_pos)[i]),
                          _as_tuple(quat_to_mat(np.asarray(m.site_quat)[i]))))
        return cls(steps=tuple(steps), point=point)

    def __call__(self, q):
        """World position (3,) and rotation matrix (3, 3) at q (the chosen coordinates)."""
        return _chain_pose(self, jnp.asarray(q))


@eqx.filter_jit  # compiled whole, so that eager calls (and their jvp/jacfwd) are not op by op
def _chain_pose(chain: KinematicChain, q):
    pos, R = jnp.zeros(3, q.dtype), jnp.eye(3, dtype=q.dtype)
    for step in chain.steps:
        if step[0] == "offset":
            pos = pos + R @ jnp.asarray(step[1], q.dtype)
            R = R @ jnp.asarray(step[2], q.dtype).reshape(3, 3)
            continue
        _, k, axis, anchor, shift = step
        # MuJoCo turns/shifts by qpos − qpos0: chosen joints q[k] − qpos0, locked ones a constant
        x = q[k] - shift if k >= 0 else jnp.asarray(shift, q.dtype)
        axis_a, anchor_a = jnp.asarray(axis, q.dtype), jnp.asarray(anchor, q.dtype)
        if step[0] == "slide":
            pos = pos + (R @ axis_a) * x
        else:
            world_anchor = pos + R @ anchor_a
            R = R @ rodrigues(axis, x)
            pos = world_anchor - R @ anchor_a
    return pos, R


def _vee(S):
    return jnp.array([S[2, 1], S[0, 2], S[1, 0]])


class MjxPose(eqx.Module):
    """World pose of a site or body from ``mjx.kinematics`` (all bodies; see :class:`KinematicChain`)."""

    system: MjcfSystem
    point: str = eqx.field(static=True)

    def __call__(self, q):
        return self.system.point_pose(self.point, q)


KINEMATICS = ("chain", "mjx")


def point_kinematics(system: MjcfSystem, point: str, kinematics: str = "chain"):
    """``pose(q) -> (position, rotation)`` of a site or body: a :class:`KinematicChain` or :class:`MjxPose`."""
    if kinematics == "chain":
        return KinematicChain.of(system, point)
    if kinematics == "mjx":
        system.point_index(point)  # refuses an unknown name
        return MjxPose(system, point)
    raise ConfigError(f"kinematics must be one of {', '.join(KINEMATICS)}, got {kinematics!r}")


class TaskSpaceTrajectory(eqx.Module):
    """φ(q, t) of the module docstring, a callable ``phi(q, t) -> (p,)`` for :class:`HolonomicConstraint`.

    ``pose(q) -> (p, R)`` is the point's forward kinematics (:func:`point_kinematics`; masses do
    not enter it); ``reference(t)`` is the target position (3,); ``axes`` are the task directions
    as rows of P; ``orientation(t)`` (optional) is the target rotation matrix R_d(t).
    """

    pose: Callable
    reference: Callable
    axes: Array = eqx.field(converter=jnp.asarray)
    orientation: Callable | None = None

    def __check_init__(self):
        if self.axes.ndim != 2 or self.axes.shape[1] != 3 or self.axes.shape[0] < 1:
            raise ConfigError(f"task axes: need a (k, 3) array of task directions, got shape {self.axes.shape}")

    @property
    def rows(self) -> int:
        """p, the number of requirements."""
        return self.axes.shape[0] + (0 if self.orientation is None else 3)

    def __call__(self, q, t):
        p, R = self.pose(q)
        phi = self.axes @ (p - self.reference(t))
        if self.orientation is None:
            return phi
        Rd = jnp.asarray(self.orientation(t))
        return jnp.concatenate([phi, 0.5 * _vee(Rd.T @ R - R.T @ Rd)])


class FixedPoint(eqx.Module):
    """r(t) = target (a constant position)."""

    target: Array = eqx.field(converter=jnp.asarray)

    def __call__(self, t):
        return self.target


class FixedRotation(eqx.Module):
    """R_d(t) = R (a constant target orientation)."""

    rotation: Array = eqx.field(converter=jnp.asarray)

    def __call__(self, t):
        return self.rotation


def task_axes(names: str | Sequence) -> Array:
    """``"xy"`` -> the rows e_x, e_y; or a (k, 3) array of directions as given."""
    if isinstance(names, str):
        bad = sorted(set(names) - set(AXES))
        if bad or not names or len(set(names)) != len(names):
            raise ConfigError(f"task axes {names!r}: use distinct letters from 'xyz' (e.g. 'xz')")
        return jnp.asarray(np.eye(3)[[AXES.index(c) for c in names]])
    return jnp.atleast_2d(jnp.asarray(names, dtype=float))


def task_space_constraint(system: MjcfSystem, point: str, reference: Callable, *, axes="xyz",
                          orientation: Callable | None = None, alpha: Gain = 20.0, beta: Gain = 100.0,
                          kinematics: str = "chain") -> HolonomicConstraint:
    """``point`` (site or body) follows ``reference(t)`` along ``axes``, stabilised by Eq. (10).

    α, β are Eq. (10)'s gains (φ̈ + α φ̇ + β φ = 0); A and b (Eq. (12a)) come by autodiff.
    ``kinematics``: ``"chain"`` (default; the point's chain only, fast to compile) or ``"mjx"``
    (``mjx.kinematics`` of the whole model); both agree to rounding (tests/test_mjcf.py).
    """
    phi = TaskSpaceTrajectory(pose=point_kinematics(system, point, kinematics), reference=reference,
                              axes=task_axes(axes), orientation=orientation)
    return HolonomicConstraint(phi=phi, alpha=alpha, beta=beta)


def end_effector(system: MjcfSystem) -> str:
    """The default task point: the last site on a moved body, else the deepest moved body."""
    site_body = np.asarray(system.model.site_bodyid)
    sites = [s for s in range(len(system.site_names)) if int(site_body[s]) in system.moved_bodies]
    if sites:
        return system.site_names[sites[-1]]
    parent = np.asarray(system.model.body_parentid)

    def depth(b):
        k = 0
        while b > 0:
            b, k = int(parent[b]), k + 1
        return k

    return system.body_names[max(system.moved_bodies, key=depth)]


def position_jacobian(system: MjcfSystem, point: str, q) -> Array:
    """∂p/∂q (3, n) of a site or body position, by forward-mode autodiff of its :class:`KinematicChain`."""
    return _jacobian(KinematicChain.of(system, point), jnp.asarray(q, dtype=float))


@functools.partial(eqx.filter_jit, compiler_options=CHECK_COMPILER_OPTIONS)
def _jacobian(chain: KinematicChain, q):
    return jax.jacfwd(lambda q_: chain(q_)[0])(q)


@functools.partial(eqx.filter_jit, compiler_options=CHECK_COMPILER_OPTIONS)
def chain_pose_at(chain: KinematicChain, q):
    """``chain(q)`` (position, rotation) in one small compiled call: host-side set-up evaluations,
    cheaper than op-by-op dispatch (XLA options of :data:`~smcjax.model.problem.CHECK_COMPILER_OPTIONS`)."""
    return chain(q)


def default_circle(system: MjcfSystem, point: str, q0, *, radius: float | None = None, period: float = 2.0,
                   plane=None, rank_tol: float = 0.05) -> tuple[Circle, Array]:
    """A circle through the point's position at q0 and the task axes it can follow there.

    The plane is spanned by the two directions the point moves most easily at q0 (the leading
    left-singular vectors of ∂p/∂q) unless ``plane = (u, v)`` is given; in it the centre lies from
    the start towards the first chosen joint's anchor (along the anchor-to-point direction projected
    on the plane), so the circle stays within the start's distance from the anchor and never asks
    for more reach than the start has (a circle centred sideways or outwards left the two-link arm's
    workspace: 0.93 m from the shoulder with 0.90 m of links).  The radius defaults to 0.2 × the
    distance from the first chosen joint's anchor to the point.  Task axes: all of x, y,
    z when ∂p/∂q has rank 3 at q0, else the two plane directions (a planar arm).  A point that
    cannot move in two directions at q0 (a singular configuration) is refused.
    """
    q0 = jnp.asarray(q0, dtype=float)
    J = np.asarray(position_jacobian(system, point, q0))
    U, sv, _ = np.linalg.svd(J)
    if len(sv) < 2 or not sv[1] > rank_tol * sv[0]:
        raise ConfigError(
            f"{system.source}: {point!r} cannot move in two directions at q0 = {np.asarray(q0).tolist()} (a "
            f"singular configuration: Jacobian singular values {np.round(sv, 6).tolist()}); start from another "
            f"configuration (a keyframe, q0=..., or a study file's [initial] q0)")
    p0 = np.asarray(chain_pose_at(KinematicChain.of(system, point), q0)[0])
    reach = p0 - _first_anchor(system, q0)
    if radius is None:
        radius = 0.2 * float(np.linalg.norm(reach))
        if not radius > 0:
            raise ConfigError(f"{system.source}: {point!r} sits on the first joint's axis; give a radius")
    plane = (U[:, 0], U[:, 1]) if plane is None else plane
    circle = Circle.through(p0, radius, period, _inward(plane, reach))
    full_rank = len(sv) >= 3 and sv[2] > rank_tol * sv[0]
    axes = jnp.eye(3) if full_rank else jnp.stack([circle.u, circle.v])
    return circle, axes


def _inward(plane, reach) -> tuple[np.ndarray, np.ndarray]:
    """The plane (u, v) turned in itself so that u is the projection of ``reach`` (anchor → start)
    on it: :meth:`Circle.through` then puts the centre at start − r·u, towards the anchor.  Kept as
    it is where the projection is tiny (``reach`` nearly normal to the plane)."""
    u, v = (np.asarray(x, dtype=float) for x in _orthonormal_pair(plane))
    w = (reach @ u) * u + (reach @ v) * v
    if not np.linalg.norm(w) > 0.1 * np.linalg.norm(reach):
        return u, v
    w = w / np.linalg.norm(w)
    return w, (u if abs(u @ w) < abs(v @ w) else v)  # the second one is orthogonalised by Circle.through


def _first_anchor(system: MjcfSystem, q) -> np.ndarray:
    """World position of the first chosen joint's anchor."""
    j = system.joint_ids[0]
    body = system.body_names[int(np.asarray(system.model.jnt_bodyid)[j])]
    pos, R = chain_pose_at(KinematicChain.of(system, f"body:{body}"), jnp.asarray(q, dtype=float))
    return np.asarray(pos + R @ jnp.asarray(np.asarray(system.model.jnt_pos)[j]))



# ----------------------------------------------------------------------------------------------
# joint-space references (a study file's [task] kind = "joints")
# ----------------------------------------------------------------------------------------------


class JointSinusoid(eqx.Module):
    """q_r(t) = q₀ + a (sin(2π t / T + φ) − sin φ) per joint: through q₀ at t = 0, about q₀."""

    q0: Array = eqx.field(converter=jnp.asarray)
    amplitude: Array = eqx.field(converter=jnp.asarray)
    period: Array = eqx.field(converter=jnp.asarray)
    phase: Array = eqx.field(converter=jnp.asarray)

    def __call__(self, t):
        w = 2 * jnp.pi / self.period
        return self.q0 + self.amplitude * (jnp.sin(w * t + self.phase) - jnp.sin(self.phase))


class JointSpline(eqx.Module):
    """A clamped cubic spline (zero velocity at both ends, C² inside) through ``(times, waypoints)``;
    held at the last waypoint after the last time."""

    times: Array = eqx.field(converter=jnp.asarray)
    values: Array = eqx.field(converter=jnp.asarray)  # (K, n)
    second: Array = eqx.field(converter=jnp.asarray)  # (K, n): q̈ at the knots

    @classmethod
    def through(cls, times, waypoints) -> JointSpline:
        """The spline's knot accelerations from the tridiagonal system (NumPy, once)."""
        t = np.asarray(times, dtype=float)
        y = np.asarray(waypoints, dtype=float)
        k, h = len(t), np.diff(t)
        A = np.zeros((k, k))
        r = np.zeros_like(y)
        A[0, :2] = [h[0] / 3, h[0] / 6]  # clamped: q̇(t_0) = 0
        r[0] = (y[1] - y[0]) / h[0]
        A[-1, -2:] = [h[-1] / 6, h[-1] / 3]  # q̇(t_K) = 0
        r[-1] = -(y[-1] - y[-2]) / h[-1]
        for i in range(1, k - 1):
            A[i, i - 1:i + 2] = [h[i - 1] / 6, (h[i - 1] + h[i]) / 3, h[i] / 6]
            r[i] = (y[i + 1] - y[i]) / h[i] - (y[i] - y[i - 1]) / h[i - 1]
        return cls(times=t, values=y, second=np.linalg.solve(A, r))

    def __call__(self, t):
        t = jnp.clip(t, self.times[0], self.times[-1])
        i = jnp.clip(jnp.searchsorted(self.times, t, side="right") - 1, 0, self.times.shape[0] - 2)
        t0, t1 = self.times[i], self.times[i + 1]
        h = t1 - t0
        a, b = (t1 - t) / h, (t - t0) / h
        y0, y1, m0, m1 = self.values[i], self.values[i + 1], self.second[i], self.second[i + 1]
        return a * y0 + b * y1 + ((a**3 - a) * m0 + (b**3 - b) * m1) * h**2 / 6


class JointError(eqx.Module):
    """φ(q, t) = q[index] − q_r(t): the chosen coordinates follow a joint-space reference."""

    reference: Callable
    index: tuple[int, ...] = eqx.field(static=True)

    def __call__(self, q, t):
        return q[jnp.asarray(self.index)] - jnp.asarray(self.reference(t))


def joint_space_constraint(reference: Callable, index: Sequence[int], *, alpha: float = 20.0,
                           beta: float = 100.0) -> HolonomicConstraint:
    """q[index] = q_r(t) as a holonomic requirement, stabilised by Eq. (10) with α, β."""
    return HolonomicConstraint(phi=JointError(reference=reference, index=tuple(int(i) for i in index)),
                               alpha=alpha, beta=beta)

__all__ = ["KINEMATICS", "Circle", "FixedPoint", "FixedRotation", "KinematicChain", "MjxPose", "TaskSpaceTrajectory",
           "JointError", "JointSinusoid", "JointSpline", "joint_space_constraint",
           "point_kinematics", "default_circle", "end_effector",
           "position_jacobian", "task_axes", "task_space_constraint"]
