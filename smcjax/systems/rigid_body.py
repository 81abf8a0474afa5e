"""Joint-space dynamics of a tree of hinge and slide joints, unrolled at trace time in jax.numpy.

The same Eq. (1), M(q) q̈ = Q(q, q̇), that MuJoCo computes for an MJCF model, from its arrays
(``body_parentid``, ``body_pos``/``body_quat``, ``body_ipos``/``body_iquat``, ``body_mass``,
``body_inertia``, ``jnt_type``/``jnt_axis``/``jnt_pos``, ``dof_armature``, ``dof_damping``,
``jnt_stiffness``/``qpos_spring``, ``opt.gravity``), with far smaller programs than MJX's
general pipeline (which handles every joint type and scans over the whole model):

* forward kinematics as ``mj_kinematics``: per body its offset from the parent, then each of its
  joints — a hinge turns the frame by q − qpos0 about its axis through its anchor, a slide
  shifts it by q − qpos0 along its axis;
* spatial vectors in world axes about a fixed origin o near the robot: a motion [ω; v_o], a
  force [n_o; f]; joint k's motion subspace S_k = [a; (p − o) × a] (hinge, axis a through p) or
  [0; a] (slide); a body's spatial inertia (m, h = m(c − o), Ī = I_c + m(|c−o|²𝟙 − (c−o)(c−o)ᵀ));
* **M** by the composite-rigid-body algorithm: M_ij = S_iᵀ I^C_b(j) S_j for joint i on the path
  from joint j's body b(j) to the root (I^C_b: the inertia of b's subtree), plus the armature on
  the diagonal;
* **bias forces** c(q, q̇) = C(q, q̇) q̇ + g(q) (MuJoCo's ``qfrc_bias``) by recursive Newton–Euler
  with q̈ = 0 and the base accelerating at −g: v_b = v_parent + Σ S_k q̇_k,
  a_b = a_parent + Σ (v × S_k) q̇_k (v: the velocity before joint k), f_b = I_b a_b + v_b ×* I_b v_b,
  c_k = S_kᵀ Σ_{subtree of b(k)} f;
* **passive forces** (``qfrc_passive``): joint springs −k (q − q_spring) and damping −d q̇;

so that Q = qfrc_passive − qfrc_bias.  Only the chosen joints are coordinates; every other
joint is held at its reference value (a constant of the kinematics), and only the bodies that
the chosen joints move carry inertia into M and Q.  Gravity compensation and fluid forces are
not implemented: :func:`unsupported` names them, and such models use MJX.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from smcjax.model.problem import CHECK_COMPILER_OPTIONS

#: mjtJoint values (MuJoCo's C enum): the joint types the tree admits
SLIDE, HINGE = 2, 3
#: mjtDisableBit values (MuJoCo's C enum) that change M or Q
DSBL_SPRING, DSBL_DAMPER, DSBL_GRAVITY = 32, 64, 128


def quat_to_mat(quat) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = (float(c) for c in np.asarray(quat, dtype=float) / np.linalg.norm(quat))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def unsupported(mj, chosen: Sequence[int]) -> str | None:
    """Why the tree cannot reproduce MuJoCo's M and Q for these chosen joints (None: it can)."""
    moved = _moved_bodies(mj, chosen)
    for j in chosen:
        if int(mj.jnt_type[j]) not in (HINGE, SLIDE):
            return f"joint {mj.joint(j).name or j!r} is neither a hinge nor a slide"
    heavy = [b for b in moved if float(mj.body_gravcomp[b]) != 0.0]
    if heavy and not int(mj.opt.disableflags) & DSBL_GRAVITY:
        return f"body {mj.body(heavy[0]).name or heavy[0]!r} has gravity compensation (gravcomp)"
    if float(mj.opt.density) > 0 or float(mj.opt.viscosity) > 0:
        return "the model has fluid forces (option density/viscosity > 0)"
    return None


def _moved_bodies(mj, chosen: Sequence[int]) -> list[int]:
    roots = {int(mj.jnt_bodyid[j]) for j in chosen}
    moved = []
    for b in range(1, mj.nbody):
        a = b
        while a > 0 and a not in roots:
            a = int(mj.body_parentid[a])
        if a > 0:
            moved.append(b)
    return moved


class RigidBodyTree:
    """The kinematic tree of an MJCF model's chosen joints, as compile-time constants.

    ``bodies``: per body on the way to a moved body, in MuJoCo's order (a parent before its
    children) — ``(id, parent slot or −1, pos, R, joints, moved)``, each joint
    ``(type, k, axis, anchor, angle0)``: coordinate ``q[k] − angle0``, or the constant ``angle0``
    when k = −1 (a held joint).  Compared by identity, so it can be a static field (every program
    embeds the structure as constants, like :class:`~smcjax.systems.mjcf.FixedModel`).
    """

    def __init__(self, mj, chosen: Sequence[int], qpos_ref):
        reason = unsupported(mj, chosen)
        if reason is not None:
            raise ValueError(f"rigid-body tree: {reason}")
        qpos_ref = np.asarray(qpos_ref, dtype=float)
        chosen = [int(j) for j in chosen]
        self.n = len(chosen)
        moved = set(_moved_bodies(mj, chosen))
        needed = set()
        for b in moved:
            while b > 0 and b not in needed:
                needed.add(b)
                b = int(mj.body_parentid[b])
        slot: dict[int, int] = {}
        bodies, self.dof_body = [], [0] * self.n
        for b in sorted(needed):
            joints = []
            for j in range(int(mj.body_jntadr[b]), int(mj.body_jntadr[b]) + int(mj.body_jntnum[b])):
                adr = int(mj.jnt_qposadr[j])
                k = chosen.index(j) if j in chosen else -1
                angle0 = float(mj.qpos0[adr]) if k >= 0 else float(qpos_ref[adr] - mj.qpos0[adr])
                joints.append((int(mj.jnt_type[j]), k, np.array(mj.jnt_axis[j], dtype=float),
                               np.array(mj.jnt_pos[j], dtype=float), angle0))
                if k >= 0:
                    self.dof_body[k] = len(bodies)
            slot[b] = len(bodies)
            bodies.append((b, slot.get(int(mj.body_parentid[b]), -1), np.array(mj.body_pos[b], dtype=float),
                           quat_to_mat(mj.body_quat[b]), tuple(joints), b in moved))
        self.bodies = tuple(bodies)
        self.inertial = {b: (np.array(mj.body_ipos[b], dtype=float), quat_to_mat(mj.body_iquat[b]))
                         for b in moved}
        self.dof_index = np.array([int(mj.jnt_dofadr[j]) for j in chosen])
        self.stiffness = np.array([float(mj.jnt_stiffness[j]) for j in chosen])
        self.qpos_spring = np.array([float(mj.qpos_spring[mj.jnt_qposadr[j]]) for j in chosen])
        flags = int(mj.opt.disableflags)
        self.spring, self.damper, self.gravity = (not flags & bit for bit in (DSBL_SPRING, DSBL_DAMPER, DSBL_GRAVITY))
        self.origin = self._origin(mj, chosen, qpos_ref)
        self.support = self._support()

    def _origin(self, mj, chosen, qpos_ref) -> np.ndarray:
        """o: the first chosen joint's body position at the reference pose (keeps |c − o| small)."""
        q = np.asarray(qpos_ref)[[int(mj.jnt_qposadr[j]) for j in chosen]]
        # one small compiled call (set-up only), cheaper than op-by-op dispatch of the chain
        at = jax.jit(lambda q_: poses(self, q_, origin=np.zeros(3))[0], compiler_options=CHECK_COMPILER_OPTIONS)
        pos = at(jnp.asarray(q))
        return np.asarray(pos[self.dof_body[0]])

    def _support(self) -> np.ndarray:
        """support[j, i]: joint j's body lies on the path from joint i's body to the root."""
        parent = [b[1] for b in self.bodies]
        sup = np.zeros((self.n, self.n), dtype=bool)
        for i in range(self.n):
            path, s = set(), self.dof_body[i]
            while s >= 0:
                path.add(s)
                s = parent[s]
            sup[:, i] = [self.dof_body[j] in path for j in range(self.n)]
        return sup

    def __repr__(self) -> str:
        return f"RigidBodyTree(n={self.n}, bodies={len(self.bodies)})"


def rodrigues(axis, angle):
    """Rodrigues: R = I + sin(θ) K + (1 − cos θ) K² for a rotation by ``angle`` about the unit ``axis``
    (a constant 3-vector: K = [axis]× and K² are NumPy constants, so only sin θ and cos θ are traced)."""
    a = np.asarray(axis, dtype=float)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + jnp.sin(angle) * K + (1 - jnp.cos(angle)) * (K @ K)


# 3-vector algebra as elementwise products and sums: XLA fuses them, where ~100 tiny dot products
# and jnp.cross calls each became their own kernel (the Jaco's M and Q compiled 2-3 times slower)


def _mm(A, B):
    """A B for 3 × 3 matrices."""
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def _mv(A, v):
    """A v for a 3 × 3 matrix and a 3-vector."""
    return jnp.sum(A * v[None, :], axis=1)


_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def _cross(a, b):
    """a × b = Σ_jk ε_ijk a_j b_k (broadcast products: no slicing of a and b)."""
    return jnp.sum(_LEVI_CIVITA * (a[:, None] * b[None, :])[None], axis=(1, 2))


def poses(tree: RigidBodyTree, q, origin=None):
    """World frames (relative to the origin o) of the tree's bodies, and the chosen joints' S_k.

    Returns ``(pos, R, S)``: per body slot its frame position (3,) and rotation (3, 3), and per
    chosen joint k its motion subspace S_k = (ω, v_o) per unit q̇_k (a pair of 3-vectors).
    """
    o = tree.origin if origin is None else origin
    pos, R, S = [], [], [None] * tree.n
    zero = jnp.zeros(3, q.dtype)
    for _, parent, p_off, R_off, joints, _ in tree.bodies:
        if parent < 0:  # a child of the world: constant offsets
            p, Rb = jnp.asarray(p_off - o, q.dtype), jnp.asarray(R_off, q.dtype)
        else:
            p, Rb = pos[parent] + _mv(R[parent], p_off), _mm(R[parent], R_off)
        for jtype, k, axis, anchor, angle0 in joints:
            x = q[k] - angle0 if k >= 0 else angle0
            world_axis, world_anchor = _mv(Rb, axis), p + _mv(Rb, anchor)
            if jtype == SLIDE:
                p = p + world_axis * x
                if k >= 0:
                    S[k] = (zero, world_axis)
            else:
                if k >= 0:
                    S[k] = (world_axis, _cross(world_anchor, world_axis))
                Rb = _mm(Rb, rodrigues(axis, x))
                p = world_anchor - _mv(Rb, anchor)
        pos.append(p)
        R.append(Rb)
    return pos, R, S


def _body_inertias(tree: RigidBodyTree, pos, R, body_mass, body_inertia):
    """Per body slot (m, h, Ī) about the origin (None for bodies the chosen joints do not move)."""
    out = []
    for s, (b, _, _, _, _, moved) in enumerate(tree.bodies):
        if not moved:
            out.append(None)
            continue
        ipos, iR = tree.inertial[b]
        Ri = _mm(R[s], iR)
        c = pos[s] + _mv(R[s], ipos)
        m = body_mass[b]
        I_c = _mm(Ri * body_inertia[b], Ri.T)
        out.append((m, m * c, I_c + m * (jnp.sum(c * c) * np.eye(3) - c[:, None] * c[None, :])))
    return out


def _apply(inertia, v):
    """Spatial inertia (m, h, Ī) times a motion (ω, v_o): (Ī ω + h × v_o, m v_o − h × ω)."""
    m, h, Ibar = inertia
    w, vo = v
    return _mv(Ibar, w) + _cross(h, vo), m * vo - _cross(h, w)


def _cross_motion(v, u):
    """v × u for motions: (ω × u_ω, ω × u_v + v_o × u_ω)."""
    w, vo = v
    return _cross(w, u[0]), _cross(w, u[1]) + _cross(vo, u[0])


def _cross_force(v, f):
    """v ×* f for a force f = (n, f): (ω × n + v_o × f, ω × f)."""
    w, vo = v
    return _cross(w, f[0]) + _cross(vo, f[1]), _cross(w, f[1])


def _add(x, y):
    return tuple(a + b for a, b in zip(x, y, strict=True))


def _scale(x, c):
    return tuple(a * c for a in x)


def _dot(u, f):
    """Power of a motion u on a force f: u_ω · n + u_v · f."""
    return jnp.sum(u[0] * f[0]) + jnp.sum(u[1] * f[1])


def _subtree_sums(tree: RigidBodyTree, items):
    """Σ over each body's subtree (children after parents, so one reverse sweep)."""
    total = list(items)
    for s in range(len(tree.bodies) - 1, -1, -1):
        parent = tree.bodies[s][1]
        if parent >= 0 and total[s] is not None:
            total[parent] = total[s] if total[parent] is None else _add(total[parent], total[s])
    return total


def mass_matrix(tree: RigidBodyTree, q, body_mass, body_inertia, dof_armature):
    """M(q) of Eq. (1) by the composite-rigid-body algorithm (module docstring), armature included."""
    pos, R, S = poses(tree, q)
    return _crba(tree, S, _body_inertias(tree, pos, R, body_mass, body_inertia), dof_armature)


def _crba(tree, S, inertias, dof_armature):
    composite = _subtree_sums(tree, inertias)
    F = [_apply(composite[tree.dof_body[i]], S[i]) for i in range(tree.n)]  # F_i = I^C_b(i) S_i
    # M_ji = S_j · F_i where j supports i (or i supports j: M_ij), else 0 — one (n, n, 6) product
    # and a masked select (O(1) traced operations; n² separate dot products grew as n²)
    Sm = jnp.stack([jnp.concatenate(s) for s in S])
    Fm = jnp.stack([jnp.concatenate(f) for f in F])
    P = jnp.sum(Sm[:, None, :] * Fm[None, :, :], axis=-1)  # P[j, i] = S_j · F_i
    sup = np.asarray(tree.support)
    M = jnp.where(sup, P, jnp.where(sup.T, P.T, jnp.zeros((), P.dtype)))
    M = 0.5 * (M + M.T)  # exactly symmetric (two joints of one body: both entries, equal to rounding)
    return M + jnp.diag(dof_armature[tree.dof_index])


def bias_forces(tree: RigidBodyTree, q, qd, body_mass, body_inertia, gravity):
    """c(q, q̇) = C(q, q̇) q̇ + g(q) (MuJoCo's qfrc_bias) by recursive Newton–Euler with q̈ = 0."""
    pos, R, S = poses(tree, q)
    return _rnea(tree, qd, S, _body_inertias(tree, pos, R, body_mass, body_inertia), gravity)


def _rnea(tree, qd, S, inertias, gravity):
    g = gravity if tree.gravity else jnp.zeros_like(gravity)
    zero = jnp.zeros(3, qd.dtype)
    a_world = (zero, -g.astype(qd.dtype))  # the base accelerates at −g: gravity on every body
    v, a, f = [], [], []
    for s, (_, parent, _, _, joints, moved) in enumerate(tree.bodies):
        vb, ab = ((zero, zero), a_world) if parent < 0 else (v[parent], a[parent])
        for _, k, *_ in joints:
            if k >= 0:
                ab = _add(ab, _scale(_cross_motion(vb, S[k]), qd[k]))
                vb = _add(vb, _scale(S[k], qd[k]))
        v.append(vb)
        a.append(ab)
        f.append(_add(_apply(inertias[s], ab), _cross_force(vb, _apply(inertias[s], vb))) if moved else None)
    F = _subtree_sums(tree, f)
    return jnp.stack([_dot(S[k], F[tree.dof_body[k]]) for k in range(tree.n)])


def passive_forces(tree: RigidBodyTree, q, qd, dof_damping):
    """qfrc_passive of the chosen joints: springs −k (q − q_spring) and damping −d q̇."""
    out = jnp.zeros_like(qd)
    if tree.spring and np.any(tree.stiffness):
        out = out - tree.stiffness * (q - tree.qpos_spring)
    if tree.damper:
        out = out - dof_damping[tree.dof_index] * qd
    return out


def mass_matrix_and_forces(tree: RigidBodyTree, q, qd, body_mass, body_inertia, dof_damping, dof_armature,
                           gravity):
    """``(M, Q)`` of Eq. (1) with Q = qfrc_passive − qfrc_bias, the kinematics computed once."""
    pos, R, S = poses(tree, q)
    inertias = _body_inertias(tree, pos, R, body_mass, body_inertia)
    M = _crba(tree, S, inertias, dof_armature)
    Q = passive_forces(tree, q, qd, dof_damping) - _rnea(tree, qd, S, inertias, gravity)
    return M, Q


__all__ = ["HINGE", "SLIDE", "RigidBodyTree", "bias_forces", "mass_matrix", "mass_matrix_and_forces",
           "passive_forces", "poses", "quat_to_mat", "rodrigues", "unsupported"]
