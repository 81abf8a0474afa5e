"""Robots described in MJCF (MuJoCo's XML) as :class:`MechanicalSystem`\\ s, through MuJoCo MJX.

For the n chosen joints q (hinge or slide; every other joint is held at its reference position),
MuJoCo's smooth dynamics give Eq. (1):

    M(q) q̈ = Q(q, q̇),   M = the joint-space inertia (``mjx.full_m``, armature included),
                         Q = qfrc_passive − qfrc_bias
                           = springs + joint damping + gravity compensation − (Coriolis/centrifugal + gravity).

Two implementations compute them (``dynamics=``), both equal to MuJoCo's C library to rounding
(tests/test_mjcf.py, ≤ 1e-12 relative):

* ``"tree"`` (the default where it applies): :mod:`smcjax.systems.rigid_body` — the
  composite-rigid-body algorithm for M and recursive Newton–Euler for the bias forces over the
  chosen joints' bodies, unrolled at trace time; small programs, fast to compile;
* ``"mjx"``: MJX's smooth pipeline (kinematics → com_pos → crb → com_vel → passive → rne), the
  reference, and the route for what the tree does not implement (gravity compensation, fluid
  forces: :func:`~smcjax.systems.rigid_body.unsupported`).

The model's actuators only say which joints are driven: their gains, control ranges and
dynamics are not used, since the controller's output is the generalised force itself (Eq. (15)).
What the smooth pipeline does not contain — contacts, joint limits, equality constraints, dry
friction (``frictionloss``), tendons — is refused at load time, naming the element, unless the
matching option says to drop it (each option's docstring states the consequence).

Uncertain parameters are named so that ``--actual``/``--spread`` address them:

* ``mass:BODY`` (kg): the body's mass; its rotational inertia is scaled with it (the same shape
  and density distribution, centre of mass and principal axes unchanged);
* ``damping:JOINT``, ``armature:JOINT``: joint damping (N·m·s/rad or N·s/m) and rotor inertia;
* ``gravity`` (m/s²): the magnitude of the model's gravity (its direction is kept).

:meth:`MjcfSystem.with_parameters` writes them into the ``mjx.Model`` with ``.at[].set``, so a
batch of draws is a batch of models whose changed fields are traced leaves (``jax.vmap`` works).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import re
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from smcjax._validation import require
from smcjax.errors import ConfigError
from smcjax.model.mechanics import MechanicalSystem
from smcjax.systems import rigid_body

#: the uncertain-parameter kinds, in the order :meth:`MjcfSystem.parameter_names` lists them
PARAMETER_KINDS: tuple[str, ...] = ("mass", "damping", "armature", "gravity")
#: kind -> (bound, allowed): a mass must be > 0 (its inertia is scaled with it), damping and armature >= 0
PHYSICAL_LOWER: dict[str, tuple[float, str]] = {"mass": (0.0, "> 0 (kg)"), "damping": (0.0, ">= 0"),
                                                "armature": (0.0, ">= 0")}
#: what to do with contacts, joint limits and dry friction, and which joints get a force
CONTACT_OPTIONS = ("refuse", "disable")
LIMIT_OPTIONS = ("check", "refuse", "ignore")
FRICTIONLOSS_OPTIONS = ("refuse", "ignore")
ACTUATION_OPTIONS = ("model", "all")
#: how M and Q are computed (module docstring); None picks "tree" where it applies, else "mjx"
DYNAMICS_OPTIONS = ("tree", "mjx")
#: mjtJoint values of the joint types MjcfSystem admits (MuJoCo's enum, fixed in its C API)
HINGE, SLIDE = 3, 2
INSTALL_HINT = "MJCF systems need MuJoCo MJX: pip install 'smcjax[mjx]' (mujoco and mujoco-mjx 3.17)"


_MUJOCO: list = []  # the imported (mujoco, mjx), once
#: the lines MJX's optional-Warp probe prints at import (dropped by :func:`import_mujoco`)
WARP_PROBE = re.compile(r"^Failed to import (warp|mujoco_warp)\b")


def import_mujoco():
    """``(mujoco, mujoco.mjx)``, or a :class:`ConfigError` saying how to install them."""
    if _MUJOCO:
        return _MUJOCO[0]
    printed = io.StringIO()
    try:
        # reason: optional heavy dependency (the [mjx] extra); its Warp probe prints 'Failed to import warp: ...'
        # and 'Failed to import mujoco_warp: ...' (mujoco/mjx/warp/__init__.py) when Warp is not installed,
        # which smcjax never uses: those lines are dropped, anything else printed is passed on to stderr
        with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(printed):
            import mujoco  # reason: optional heavy dependency (the [mjx] extra)
            from mujoco import mjx  # reason: optional heavy dependency (the [mjx] extra)
    except ImportError as err:
        raise ConfigError(f"{INSTALL_HINT} ({err})") from None
    finally:
        rest = [line for line in printed.getvalue().splitlines() if line.strip() and not WARP_PROBE.match(line)]
        if rest:
            print(*rest, sep=chr(10), file=sys.stderr)
    _MUJOCO.append((mujoco, mjx))
    return mujoco, mjx


def mujoco_available() -> bool:
    """Whether :func:`import_mujoco` would succeed."""
    try:
        import_mujoco()
    except ConfigError:
        return False
    return True


# ----------------------------------------------------------------------------------------------
# the system
# ----------------------------------------------------------------------------------------------


class FixedModel:
    """The loaded ``mjx.Model`` and the reference configuration, held as compile-time constants.

    Compared by identity, so it can be a static field: every program compiled for a system
    embeds its kinematic structure as constants.  (Passed as traced arguments instead, the
    integer index arrays of the model made ``mjx.kinematics`` ~700 times slower to run on CPU:
    1.7 s against 2.5 ms per call for gymnasium's pusher.)
    """

    def __init__(self, model, qpos_ref: np.ndarray, mj=None):
        self.model = model
        self.mj = mj  # the mujoco.MjModel it came from (host arrays)
        self.qpos_ref = np.asarray(qpos_ref, dtype=float)
        self.base_mass = np.asarray(model.body_mass)
        self.base_inertia = np.asarray(model.body_inertia)

    def __repr__(self) -> str:
        return f"FixedModel(nbody={self.model.nbody}, nq={self.model.nq})"


class MjcfSystem(MechanicalSystem):
    """An MJCF robot's chosen joints as Eq. (1): ``M(q) q̈ = Q(q, q̇)`` from MJX (module docstring).

    Build it with :meth:`from_xml` (or :meth:`from_xml_string`, :meth:`from_model`).  Its pytree
    leaves are the uncertain fields of the ``mjx.Model`` (body masses and inertias, joint damping
    and armature, gravity), so a batch of uncertain arms is an ``MjcfSystem`` with batched leaves;
    the rest of the model is a compile-time constant (:class:`FixedModel`, and the
    :class:`~smcjax.systems.rigid_body.RigidBodyTree` that ``dynamics="tree"`` evaluates).
    """

    body_mass: Array
    body_inertia: Array
    dof_damping: Array
    dof_armature: Array
    gravity: Array
    fixed: FixedModel = eqx.field(static=True)
    joint_names: tuple[str, ...] = eqx.field(static=True)
    joint_ids: tuple[int, ...] = eqx.field(static=True)
    moved_bodies: tuple[int, ...] = eqx.field(static=True)  # bodies that the chosen joints move
    qpos_index: tuple[int, ...] = eqx.field(static=True)
    dof_index: tuple[int, ...] = eqx.field(static=True)
    parameter_table: tuple[tuple[str, str, int], ...] = eqx.field(static=True)  # (name, kind, index)
    gravity_direction: tuple[float, float, float] = eqx.field(static=True)
    body_names: tuple[str, ...] = eqx.field(static=True)
    site_names: tuple[str, ...] = eqx.field(static=True)
    limits: tuple[tuple[float, float] | None, ...] = eqx.field(static=True)  # per chosen joint
    notes: tuple[str, ...] = eqx.field(static=True)  # what was dropped or locked, for describe()
    source: str = eqx.field(static=True, default="")
    dynamics: str = eqx.field(static=True, default="mjx")  # "tree" or "mjx" (module docstring)
    tree: rigid_body.RigidBodyTree | None = eqx.field(static=True, default=None)  # None: the tree cannot

    @property
    def model(self):
        """The ``mjx.Model`` with this system's (possibly traced) uncertain fields."""
        m = self.fixed.model
        return m.replace(body_mass=self.body_mass, body_inertia=self.body_inertia, dof_damping=self.dof_damping,
                         dof_armature=self.dof_armature, opt=m.opt.replace(gravity=self.gravity))

    @property
    def qpos_ref(self) -> np.ndarray:
        """The full reference configuration (the locked joints stay here)."""
        return self.fixed.qpos_ref

    # -- construction --------------------------------------------------------------------------

    @classmethod
    def from_xml(cls, path: str | os.PathLike, joints: Sequence[str] | None = None, **options) -> MjcfSystem:
        """Load an MJCF file; ``joints`` and ``options`` as :meth:`from_model`."""
        mujoco, _ = import_mujoco()
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ConfigError(f"MJCF file {path!r} does not exist")
        try:
            mj = mujoco.MjModel.from_xml_path(path)
        except ValueError as err:
            raise ConfigError(f"MJCF file {path}: MuJoCo cannot load it: {err}") from None
        return cls.from_model(mj, joints, source=path, **options)

    @classmethod
    def from_xml_string(cls, xml: str, joints: Sequence[str] | None = None, **options) -> MjcfSystem:
        """Load MJCF text; ``joints`` and ``options`` as :meth:`from_model`."""
        mujoco, _ = import_mujoco()
        try:
            mj = mujoco.MjModel.from_xml_string(xml)
        except ValueError as err:
            raise ConfigError(f"MJCF text: MuJoCo cannot load it: {err}") from None
        return cls.from_model(mj, joints, source=options.pop("source", "<xml string>"), **options)

    @classmethod
    def from_model(cls, mj, joints: Sequence[str] | None = None, *, lock: Sequence[str] = (),
                   actuation: str = "model", contacts: str = "refuse", limits: str = "check",
                   frictionloss: str = "refuse", keyframe: str | int | None = None,
                   q0: Sequence[float] | None = None, dynamics: str | None = None,
                   source: str = "") -> MjcfSystem:
        """An :class:`MjcfSystem` from a ``mujoco.MjModel`` (copied; the argument is not changed).

        * ``joints``: the generalised coordinates q, in this order (default: the driven joints,
          see ``actuation``).  Every other joint must be in ``lock`` or in a subtree that the
          chosen joints do not move (e.g. a target marker); it is held at its reference position.
        * ``lock``: joints held at their reference position (welded: their constraint force
          never enters the equations of the chosen joints).
        * ``actuation``: ``"model"`` — a joint is driven when a joint actuator of the model acts
          on it (a model without any ``<actuator>`` is refused, as one with undriven chosen joints);
          ``"all"`` — every joint has an ideal joint motor.  A chosen joint that is not driven is
          refused: Eq. (15)'s force M u acts on every coordinate (a fully actuated system).
        * ``contacts``: ``"refuse"`` (default) refuses a model in which two geoms moved by the
          chosen joints could touch (contype/conaffinity, explicit pairs); ``"disable"`` turns
          contacts off: bodies then pass through each other and the floor, so results hold only
          for motions that touch nothing.
        * ``limits``: ``"check"`` (default) refuses a reference configuration outside a joint's
          range; during the motion limits are not enforced (check with :meth:`limit_violation`);
          ``"refuse"`` refuses any limited chosen joint; ``"ignore"`` checks nothing.
        * ``frictionloss``: ``"refuse"`` (default) or ``"ignore"`` (dry joint friction, a
          constraint force in MuJoCo, is left out: the arm is modelled without it).
        * ``keyframe``: name or index of the keyframe giving the reference configuration
          (default: the keyframe ``"home"`` if there is one, else ``qpos0``).
        * ``q0``: the chosen joints' reference values (overriding the keyframe's), e.g. a start
          inside every joint range; :attr:`q0` returns them.
        * ``dynamics``: ``"tree"`` (composite-rigid-body + Newton–Euler, fast to compile),
          ``"mjx"`` (MJX's pipeline) or None (default: ``"tree"`` unless the model has what it does
          not implement — gravity compensation, fluid forces — then ``"mjx"``, said in
          :meth:`describe`).  Both give MuJoCo's M and Q to rounding.
        """
        mujoco, mjx = import_mujoco()
        _check_option("actuation", actuation, ACTUATION_OPTIONS)
        _check_option("contacts", contacts, CONTACT_OPTIONS)
        _check_option("limits", limits, LIMIT_OPTIONS)
        _check_option("frictionloss", frictionloss, FRICTIONLOSS_OPTIONS)
        if dynamics is not None:
            _check_option("dynamics", dynamics, DYNAMICS_OPTIONS)
        mj = _copy_model(mujoco, mj)
        label = source or "MJCF model"
        info = _ModelInfo(mujoco, mj, label)
        info.refuse_unsupported()
        chosen = info.choose_joints(joints, lock, actuation)
        qpos_ref = info.reference_qpos(keyframe)
        if q0 is not None:
            q0 = np.asarray(q0, dtype=float)
            if q0.shape != (len(chosen),) or not np.all(np.isfinite(q0)):
                raise ConfigError(f"{label}: q0 must hold {len(chosen)} finite values (one per chosen joint: "
                                  f"{', '.join(info.joint_name(j) for j in chosen)}), got {q0.tolist()}")
            qpos_ref[[int(mj.jnt_qposadr[j]) for j in chosen]] = q0
        notes = list(info.notes)
        notes += info.check_contacts(chosen, contacts)
        notes += info.check_frictionloss(chosen, frictionloss)
        bounds = info.check_limits(chosen, qpos_ref, limits)
        dynamics, tree, note = _choose_dynamics(mj, chosen, qpos_ref, dynamics, label)
        notes += [note] if note else []
        # smcjax never calls MJX's collision code: switch every geom off so that put_model does not
        # refuse geom-type pairs it cannot collide (e.g. cylinder-mesh), whatever ``contacts`` says
        mj.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        mj.geom_contype[:] = 0
        mj.geom_conaffinity[:] = 0
        notes += _clear_inert_flags(mujoco, mj)
        try:
            model = mjx.put_model(mj)
        except (NotImplementedError, ValueError) as err:
            raise ConfigError(f"{label}: MuJoCo MJX cannot take this model: {_plain_mjx_error(err)}") from None
        gravity = np.asarray(mj.opt.gravity, dtype=float)
        g = float(np.linalg.norm(gravity))
        # the leaves as uncommitted arrays (from NumPy), like every array with_parameters makes:
        # committed and uncommitted arguments are separate entries of jit's cache (a recompile)
        leaf = lambda x: jnp.asarray(np.asarray(x))  # noqa: E731
        return cls(
            body_mass=leaf(model.body_mass),
            body_inertia=leaf(model.body_inertia),
            dof_damping=leaf(model.dof_damping),
            dof_armature=leaf(model.dof_armature),
            gravity=leaf(model.opt.gravity),
            fixed=FixedModel(model, qpos_ref, mj),
            joint_names=tuple(info.joint_name(j) for j in chosen),
            joint_ids=tuple(int(j) for j in chosen),
            moved_bodies=tuple(sorted(info.moved_bodies(chosen))),
            qpos_index=tuple(int(mj.jnt_qposadr[j]) for j in chosen),
            dof_index=tuple(int(mj.jnt_dofadr[j]) for j in chosen),
            parameter_table=info.parameter_table(chosen),
            gravity_direction=tuple(float(x) for x in (gravity / g if g > 0 else (0.0, 0.0, -1.0))),
            body_names=tuple(info.body_name(b) for b in range(mj.nbody)),
            site_names=tuple(mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_SITE, s) or f"site{s}"
                             for s in range(mj.nsite)),
            limits=bounds,
            notes=tuple(notes),
            source=label,
            dynamics=dynamics,
            tree=tree,
        )

    # -- Eq. (1) ---------------------------------------------------------------------------------

    @property
    def n(self) -> int:
        """Number of generalised coordinates (chosen joints)."""
        return len(self.joint_names)

    @property
    def q0(self) -> Array:
        """The chosen joints' reference configuration (keyframe or ``q0`` option)."""
        return jnp.asarray(self.qpos_ref[np.asarray(self.qpos_index)])

    def full_state(self, q, qd=None):
        """``(qpos, qvel)`` of the whole model: q in the chosen slots, the locked joints at rest."""
        q = jnp.asarray(q)
        qpos = jnp.asarray(self.qpos_ref, dtype=q.dtype).at[np.asarray(self.qpos_index)].set(q)
        qvel = jnp.zeros(self.fixed.model.nv, dtype=q.dtype)
        if qd is not None:
            qvel = qvel.at[np.asarray(self.dof_index)].set(jnp.asarray(qd))
        return qpos, qvel

    def kinematics(self, q):
        """MJX data after forward kinematics at q (``xpos``, ``xmat``, ``site_xpos``, ...)."""
        return _kinematics(self, q)

    def mass_matrix(self, q, t=0.0):
        """M(q) of Eq. (1) for the chosen joints (armature included)."""
        if self.dynamics == "tree":
            return _tree_mass_matrix(self, q)
        return _mass_matrix(self, q)

    def forces(self, q, qd, t=0.0):
        """Q(q, q̇) = qfrc_passive − qfrc_bias of Eq. (1) for the chosen joints."""
        if self.dynamics == "tree":
            return _tree_forces(self, q, qd)
        return _forces(self, q, qd)

    def mass_matrix_and_forces(self, q, qd, t=0.0):
        """``(M, Q)`` from one pass (the kinematics computed once for both)."""
        if self.dynamics == "tree":
            return _tree_mass_matrix_and_forces(self, q, qd)
        return _mass_matrix_and_forces(self, q, qd)

    def with_dynamics(self, dynamics: str) -> MjcfSystem:
        """The same system with M and Q computed by ``"tree"`` or ``"mjx"`` (module docstring)."""
        _check_option("dynamics", dynamics, DYNAMICS_OPTIONS)
        if dynamics == "tree" and self.tree is None:
            reason = rigid_body.unsupported(self.fixed.mj, self.joint_ids)
            raise ConfigError(f"{self.source}: dynamics='tree' cannot compute this model ({reason}); use 'mjx'")
        return dataclasses.replace(self, dynamics=dynamics)

    def acceleration(self, q, qd, t=0.0):
        """a = M⁻¹ Q (Eq. (2)) from one pass of the pipeline."""
        M, Q = self.mass_matrix_and_forces(q, qd, t)
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(M), Q)

    # -- uncertain parameters ----------------------------------------------------------------------

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """``mass:BODY`` ..., ``damping:JOINT`` ..., ``armature:JOINT`` ..., ``gravity``."""
        return tuple(name for name, _, _ in self.parameter_table)

    def parameters(self) -> dict[str, float]:
        """The current value of every uncertain parameter (concrete models only)."""
        out = {}
        for name, kind, i in self.parameter_table:
            out[name] = float(_read_parameter(self, kind, i))
        return out

    def with_parameters(self, values: Mapping[str, Any]) -> MjcfSystem:
        """A copy with some uncertain parameters replaced (values may be traced).

        ``mass:BODY`` also scales the body's inertia by mass / loaded mass.
        """
        table = {name: (kind, i) for name, kind, i in self.parameter_table}
        unknown = sorted(set(values) - set(table))
        if unknown:
            raise ConfigError(f"{self.source}: unknown parameter(s) {', '.join(unknown)}; "
                              f"allowed: {', '.join(self.parameter_names)}")
        mass, inertia, damping, armature, gravity = (
            self.body_mass, self.body_inertia, self.dof_damping, self.dof_armature, self.gravity)
        for name, value in values.items():
            kind, i = table[name]
            if kind in PHYSICAL_LOWER:  # concrete values only (draws inside vmap are traced)
                low, allowed = PHYSICAL_LOWER[kind]
                strict = kind == "mass"
                require(self.source, name, value, lambda v, low=low, strict=strict: v > low if strict else v >= low,
                        allowed)
            v = jnp.asarray(value, dtype=mass.dtype)
            if kind == "mass":
                mass = mass.at[i].set(v)
                inertia = inertia.at[i].set(jnp.asarray(self.fixed.base_inertia[i]) * (v / self.fixed.base_mass[i]))
            elif kind == "damping":
                damping = damping.at[i].set(v)
            elif kind == "armature":
                armature = armature.at[i].set(v)
            else:
                gravity = v * jnp.asarray(self.gravity_direction, dtype=mass.dtype)
        return eqx.tree_at(lambda s: (s.body_mass, s.body_inertia, s.dof_damping, s.dof_armature, s.gravity),
                           self, (mass, inertia, damping, armature, gravity))

    # -- kinematics of points, limits ---------------------------------------------------------------

    def point_index(self, point: str) -> tuple[str, int]:
        """``("site", i)`` or ``("body", i)`` for a site or body name (a site first, unless the name
        is written ``body:NAME``; ``site:NAME`` is accepted too)."""
        kind, sep, name = point.partition(":")
        if sep and kind in ("site", "body"):
            names = self.site_names if kind == "site" else self.body_names
            if name in names:
                return kind, names.index(name)
        elif point in self.site_names:
            return "site", self.site_names.index(point)
        elif point in self.body_names:
            return "body", self.body_names.index(point)
        raise ConfigError(f"{self.source}: no site or body named {point!r}; sites: "
                          f"{', '.join(self.site_names) or '(none)'}; bodies: {', '.join(self.body_names)}")

    def point_pose(self, point: str, q):
        """World position (3,) and rotation matrix (3, 3) of a site or body frame at q."""
        kind, i = self.point_index(point)
        d = self.kinematics(q)
        if kind == "site":
            return d.site_xpos[i], d.site_xmat[i].reshape(3, 3)
        return d.xpos[i], d.xmat[i].reshape(3, 3)

    def limit_violation(self, q) -> Array:
        """How far (rad or m) each chosen joint is outside its range (0 inside; 0 when unlimited).

        Works on a trajectory ``q`` of shape (..., n): joint limits are not enforced by the
        smooth dynamics, so check a simulated motion with ``limit_violation(tr.qc).max()``.
        """
        q = jnp.asarray(q)
        lo = jnp.asarray([-jnp.inf if b is None else b[0] for b in self.limits], dtype=q.dtype)
        hi = jnp.asarray([jnp.inf if b is None else b[1] for b in self.limits], dtype=q.dtype)
        return jnp.maximum(jnp.maximum(lo - q, q - hi), 0.0)

    def joint_table(self) -> list[dict[str, Any]]:
        """One entry per chosen joint: ``name``, ``type`` (hinge/slide), ``unit``, ``range`` (None:
        unlimited), ``actuators`` (name, gear, ctrlrange, forcerange of each joint actuator acting on it)
        and ``force_limit``: the largest |generalised force| the model's actuators can apply (N·m for a
        hinge, N for a slide: the sum over its actuators of min(max|ctrlrange| × |gear| if ctrllimited,
        max|forcerange| if forcelimited), capped by the joint's actuatorfrcrange; None: unlimited)."""
        mj = self.fixed.mj
        out = []
        for name, j, bounds in zip(self.joint_names, self.joint_ids, self.limits, strict=True):
            hinge = int(mj.jnt_type[j]) == HINGE
            actuators, total = [], 0.0
            for a in range(mj.nu):
                if int(mj.actuator_trnid[a, 0]) != j or int(mj.actuator_trntype[a]) not in (0, 1):
                    continue
                gear = float(abs(mj.actuator_gear[a, 0]))
                ctrl = mj.actuator_ctrlrange[a].tolist() if mj.actuator_ctrllimited[a] else None
                force = mj.actuator_forcerange[a].tolist() if mj.actuator_forcelimited[a] else None
                caps = ([max(abs(c) for c in ctrl) * gear] if ctrl else []) + ([max(abs(f) for f in force)]
                                                                                if force else [])
                total = total + min(caps) if caps and total is not None else None
                actuators.append({"name": _mj_name(mj, "actuator", a), "gear": gear, "ctrlrange": ctrl,
                                  "forcerange": force})
            if not actuators:
                total = None  # an ideal motor (actuation "all")
            if total is not None and getattr(mj, "jnt_actfrclimited", None) is not None and mj.jnt_actfrclimited[j]:
                total = min(total, float(np.max(np.abs(mj.jnt_actfrcrange[j]))))
            out.append({"name": name, "type": "hinge" if hinge else "slide", "unit": "rad" if hinge else "m",
                        "range": None if bounds is None else [float(bounds[0]), float(bounds[1])],
                        "actuators": actuators, "force_limit": total,
                        "force_unit": "N·m" if hinge else "N"})
        return out

    def force_limits(self) -> np.ndarray:
        """Per chosen joint, :meth:`joint_table`'s ``force_limit`` (inf: unlimited)."""
        return np.asarray([np.inf if r["force_limit"] is None else r["force_limit"] for r in self.joint_table()])

    def describe(self) -> str:
        """A few lines: source, coordinates, parameters, and what was locked or left out."""
        lines = [f"{self.source}: {self.n} coordinates ({', '.join(self.joint_names)}), dynamics={self.dynamics!r}",
                 f"  uncertain parameters: {', '.join(self.parameter_names)}"]
        lines += [f"  note: {note}" for note in self.notes]
        return "\n".join(lines)


def _mj_name(mj, kind: str, i: int) -> str:
    mujoco, _ = import_mujoco()
    obj = {"actuator": mujoco.mjtObj.mjOBJ_ACTUATOR}[kind]
    return mujoco.mj_id2name(mj, obj, i) or f"{kind}{i}"


#: <option><flag .../> enable bits that change no force of the smooth dynamics smcjax uses (M, Q): energy
#: bookkeeping, forward/inverse comparison, discrete inverse, multi-CCD, contact override, islands, sleeping
INERT_ENABLE_FLAGS = {"mjENBL_ENERGY": "energy", "mjENBL_FWDINV": "fwdinv", "mjENBL_INVDISCRETE": "invdiscrete",
                      "mjENBL_MULTICCD": "multiccd", "mjENBL_OVERRIDE": "override", "mjENBL_ISLAND": "island",
                      "mjENBL_SLEEP": "sleep"}


def _clear_inert_flags(mujoco, mj) -> list[str]:
    """Switch off the :data:`INERT_ENABLE_FLAGS` (MJX refuses some, e.g. energy); a note naming them."""
    cleared = []
    for enum_name, xml in INERT_ENABLE_FLAGS.items():
        bit = getattr(mujoco.mjtEnableBit, enum_name, None)
        if bit is not None and mj.opt.enableflags & int(bit):
            mj.opt.enableflags &= ~int(bit)
            cleared.append(f'<flag {xml}="enable"/>')
    if not cleared:
        return []
    return [f"accepted and ignored (they change no force of the dynamics): {', '.join(cleared)}"]


def _plain_mjx_error(err: Exception) -> str:
    """MJX's bare enum messages (``mjtEnableBit.mjENBL_X``) as a sentence naming the XML attribute."""
    text = str(err)
    for prefix, tag in (("mjtEnableBit.mjENBL_", "enable"), ("mjtDisableBit.mjDSBL_", "disable")):
        if prefix in text:
            flag = text.split(prefix, 1)[1].split()[0].strip("'\".,").lower()
            return (f'the model sets <option><flag {flag}="{tag}"/>, which MJX does not implement; remove that '
                    f"attribute from the XML ({text})")
    return text


def _choose_dynamics(mj, chosen, qpos_ref, dynamics, label: str):
    """``(dynamics, tree or None, note)`` for from_model's ``dynamics`` option."""
    reason = rigid_body.unsupported(mj, chosen)
    if reason is not None and dynamics == "tree":
        raise ConfigError(f"{label}: dynamics='tree' cannot compute this model: {reason}; use dynamics='mjx'")
    tree = None if reason is not None else rigid_body.RigidBodyTree(mj, chosen, qpos_ref)
    if dynamics is None:
        dynamics = "tree" if tree is not None else "mjx"
    note = f"M and Q by MJX (the rigid-body tree cannot: {reason})" if reason and dynamics == "mjx" else ""
    return dynamics, tree, note


def _check_option(name: str, value, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"MjcfSystem: {name} must be one of {', '.join(allowed)}, got {value!r}")


def _copy_model(mujoco, mj):
    if not isinstance(mj, mujoco.MjModel):
        raise ConfigError(f"MjcfSystem.from_model: expected a mujoco.MjModel, got {type(mj).__name__}")
    return mj.__copy__()


def _read_parameter(system: MjcfSystem, kind: str, i: int):
    if kind == "mass":
        return system.body_mass[i]
    if kind == "damping":
        return system.dof_damping[i]
    if kind == "armature":
        return system.dof_armature[i]
    return jnp.linalg.norm(system.gravity)


# ----------------------------------------------------------------------------------------------
# the MJX pipeline (jitted so that eager calls, e.g. TrackingProblem's checks, stay fast)
# ----------------------------------------------------------------------------------------------


def _data(system: MjcfSystem, m, q, qd=None):
    _, mjx = import_mujoco()
    qpos, qvel = system.full_state(q, qd)
    return mjx.make_data(m).replace(qpos=qpos, qvel=qvel)


def _positions(m, d):
    _, mjx = import_mujoco()
    return mjx.com_pos(m, mjx.kinematics(m, d))


def _chosen_m(system: MjcfSystem, m, d):
    _, mjx = import_mujoco()
    idx = np.asarray(system.dof_index)
    return mjx.full_m(m, mjx.crb(m, d))[np.ix_(idx, idx)]


def _chosen_q(system: MjcfSystem, m, d):
    _, mjx = import_mujoco()
    d = mjx.rne(m, mjx.passive(m, mjx.com_vel(m, d)))
    return (d.qfrc_passive - d.qfrc_bias)[np.asarray(system.dof_index)]


@eqx.filter_jit
def _kinematics(system: MjcfSystem, q):
    _, mjx = import_mujoco()
    m = system.model
    return mjx.kinematics(m, _data(system, m, q))


@eqx.filter_jit
def _mass_matrix(system: MjcfSystem, q):
    m = system.model
    return _chosen_m(system, m, _positions(m, _data(system, m, q)))


@eqx.filter_jit
def _forces(system: MjcfSystem, q, qd):
    m = system.model
    return _chosen_q(system, m, _positions(m, _data(system, m, q, qd)))


@eqx.filter_jit
def _mass_matrix_and_forces(system: MjcfSystem, q, qd):
    m = system.model
    d = _positions(m, _data(system, m, q, qd))
    return _chosen_m(system, m, d), _chosen_q(system, m, d)


def _tree_arrays(system: MjcfSystem):
    return system.body_mass, system.body_inertia, system.dof_damping, system.dof_armature, system.gravity


@eqx.filter_jit
def _tree_mass_matrix(system: MjcfSystem, q):
    return rigid_body.mass_matrix(system.tree, q, system.body_mass, system.body_inertia, system.dof_armature)


@eqx.filter_jit
def _tree_forces(system: MjcfSystem, q, qd):
    tree = system.tree
    bias = rigid_body.bias_forces(tree, q, qd, system.body_mass, system.body_inertia, system.gravity)
    return rigid_body.passive_forces(tree, q, qd, system.dof_damping) - bias


@eqx.filter_jit
def _tree_mass_matrix_and_forces(system: MjcfSystem, q, qd):
    return rigid_body.mass_matrix_and_forces(system.tree, q, qd, *_tree_arrays(system))


# ----------------------------------------------------------------------------------------------
# load-time checks on the MuJoCo model
# ----------------------------------------------------------------------------------------------


class _ModelInfo:
    """Read-only questions about a ``mujoco.MjModel``, and the load-time refusals."""

    def __init__(self, mujoco, mj, label: str):
        self.mujoco, self.mj, self.label = mujoco, mj, label
        self.notes: list[str] = []

    def enum(self, enum: str, member: str) -> int:
        """A MuJoCo enum value as an int (``enum("mjtJoint", "mjJNT_FREE")``)."""
        return int(getattr(getattr(self.mujoco, enum), member))

    def disabled(self, *flags: str) -> bool:
        """Whether any of these ``mjDSBL_*`` flags is set in the model's options."""
        return any(int(self.mj.opt.disableflags) & self.enum("mjtDisableBit", f"mjDSBL_{f}") for f in flags)

    def _name(self, obj, i: int, prefix: str) -> str:
        return self.mujoco.mj_id2name(self.mj, obj, i) or f"{prefix}{i}"

    def joint_name(self, j: int) -> str:
        return self._name(self.mujoco.mjtObj.mjOBJ_JOINT, j, "joint")

    def body_name(self, b: int) -> str:
        return "world" if b == 0 else self._name(self.mujoco.mjtObj.mjOBJ_BODY, b, "body")

    def geom_name(self, g: int) -> str:
        return self._name(self.mujoco.mjtObj.mjOBJ_GEOM, g, "geom")

    def refuse_unsupported(self) -> None:
        """Free/ball joints, nq ≠ nv, active equality constraints, tendons, flexes."""
        mj = self.mj
        free, ball = self.enum("mjtJoint", "mjJNT_FREE"), self.enum("mjtJoint", "mjJNT_BALL")
        for j in range(mj.njnt):
            if int(mj.jnt_type[j]) in (free, ball):
                kind = "free" if int(mj.jnt_type[j]) == free else "ball"
                raise ConfigError(
                    f"{self.label}: joint {self.joint_name(j)!r} (body {self.body_name(mj.jnt_bodyid[j])!r}) is a "
                    f"{kind} joint; smcjax takes hinge and slide joints only (q̇ = dq/dt, nq = nv)")
        if mj.nq != mj.nv:
            raise ConfigError(f"{self.label}: nq = {mj.nq} != nv = {mj.nv}; smcjax needs q̇ = dq/dt")
        for e in range(mj.neq):
            if mj.eq_active0[e]:
                name = self._name(self.mujoco.mjtObj.mjOBJ_EQUALITY, e, "equality")
                raise ConfigError(
                    f"{self.label}: equality constraint {name!r} ({self.mujoco.mjtEq(mj.eq_type[e]).name}) is "
                    f"active; smcjax computes no equality-constraint forces: remove it or set active='false'")
        if mj.ntendon:
            name = self._name(self.mujoco.mjtObj.mjOBJ_TENDON, 0, "tendon")
            raise ConfigError(f"{self.label}: tendon {name!r}: tendons are not supported (their forces, "
                              f"limits and armature are not part of smcjax's model); remove them")
        if mj.nflex:
            raise ConfigError(f"{self.label}: flexible bodies (flex) are not supported")

    def _actuated(self) -> set[int]:
        mj = self.mj
        joint_trn = (self.enum("mjtTrn", "mjTRN_JOINT"), self.enum("mjtTrn", "mjTRN_JOINTINPARENT"))
        return {int(mj.actuator_trnid[a, 0]) for a in range(mj.nu) if int(mj.actuator_trntype[a]) in joint_trn}

    def _joint_id(self, name: str) -> int:
        j = self.mujoco.mj_name2id(self.mj, self.mujoco.mjtObj.mjOBJ_JOINT, name)
        if j < 0:
            names = ", ".join(self.joint_name(i) for i in range(self.mj.njnt))
            raise ConfigError(f"{self.label}: no joint named {name!r}; joints: {names}")
        return int(j)

    def moved_bodies(self, joints: Sequence[int]) -> set[int]:
        """Bodies moved by the given joints (their bodies and all descendants)."""
        mj = self.mj
        roots = {int(mj.jnt_bodyid[j]) for j in joints}
        return {b for b in range(mj.nbody) if self._ancestors(b) & roots}

    def _ancestors(self, b: int) -> set[int]:
        out = set()
        while b > 0:
            out.add(b)
            b = int(self.mj.body_parentid[b])
        return out

    def choose_joints(self, joints, lock, actuation) -> list[int]:
        """The chosen joints (ids, in order), after the actuation and locking rules."""
        mj = self.mj
        if mj.nu == 0 and actuation == "model":  # as a model with some unactuated joints: refused, not assumed
            raise ConfigError(
                f"{self.label}: the model has no <actuator>, so no joint is driven, and smcjax's controller force "
                f"M u (Eq. (15)) acts on every coordinate.  To give every joint an ideal motor, set "
                f'actuation = "all" in the study file\'s [system] table (Python: actuation="all"), or add joint '
                f"actuators (<motor joint=...>) to the model")
        actuated = set(range(mj.njnt)) if actuation == "all" else self._actuated()
        locked = [self._joint_id(name) for name in lock]
        if joints is None:
            chosen = [j for j in range(mj.njnt) if j in actuated and j not in locked]
        else:
            chosen = [self._joint_id(name) for name in joints]
        if not chosen:
            raise ConfigError(f"{self.label}: no joint to control (joints={joints!r}, lock={list(lock)!r})")
        dup = sorted({self.joint_name(j) for j in chosen if chosen.count(j) > 1} | set(
            self.joint_name(j) for j in chosen if j in locked))
        if dup:
            raise ConfigError(f"{self.label}: joint(s) {', '.join(dup)} given twice (in joints and/or lock)")
        undriven = [j for j in chosen if j not in actuated]
        if joints is None:  # the driven joints were chosen: a moved joint without an actuator is underactuation
            undriven += [j for j in self._unchosen_moving(chosen, locked) if j not in actuated]
        if undriven:
            self._refuse_underactuated(sorted(set(undriven)), actuated, locked, joints is not None)
        self._check_unchosen(chosen, locked)
        return chosen

    def _unchosen_moving(self, chosen, locked) -> list[int]:
        """Joints neither chosen nor locked that sit on the chosen joints' chain (they would move)."""
        chain = self.moved_bodies(chosen) | set().union(*(self._ancestors(int(self.mj.jnt_bodyid[j])) for j in chosen))
        return [j for j in range(self.mj.njnt)
                if j not in chosen and j not in locked and int(self.mj.jnt_bodyid[j]) in chain]

    def _refuse_underactuated(self, undriven, actuated, locked, listed: bool = False) -> None:
        """One message for an underactuated model, with the study-file keys that resolve it."""
        names = [self.joint_name(j) for j in undriven]
        driven = [self.joint_name(j) for j in range(self.mj.njnt) if j in actuated]
        quoted = ", ".join(f'"{n}"' for n in [*(self.joint_name(j) for j in locked), *names])
        raise ConfigError(
            f"{self.label}: joint(s) {', '.join(names)} have no joint actuator in the model (driven: "
            f"{', '.join(driven) or 'none'}), so the model is underactuated; smcjax's controller force M u "
            f"(Eq. (15)) acts on every coordinate.  In the study file's [system] table give either "
            f'actuation = "all" (an ideal motor on every joint) or lock = [{quoted}] (held at the reference '
            f"position{', and leave them out of joints' if listed else ''})")

    def _check_unchosen(self, chosen, locked) -> None:
        moved = self.moved_bodies(chosen)
        chain = moved | set().union(*(self._ancestors(int(self.mj.jnt_bodyid[j])) for j in chosen))
        auto = []
        for j in range(self.mj.njnt):
            if j in chosen or j in locked:
                continue
            if int(self.mj.jnt_bodyid[j]) in chain:
                raise ConfigError(
                    f"{self.label}: joint {self.joint_name(j)!r} moves with the chosen joints but is neither chosen "
                    f"nor locked; add it to joints (if driven) or to lock (held at its reference position)")
            auto.append(self.joint_name(j))
        if locked:
            self.notes.append(f"locked at the reference position: {', '.join(self.joint_name(j) for j in locked)}")
        if auto:
            self.notes.append(f"held at the reference position (not moved by the chosen joints): {', '.join(auto)}")

    def reference_qpos(self, keyframe) -> np.ndarray:
        mj = self.mj
        if keyframe is None:
            k = self.mujoco.mj_name2id(mj, self.mujoco.mjtObj.mjOBJ_KEY, "home")
            return np.array(mj.key_qpos[k] if k >= 0 else mj.qpos0, dtype=float)
        if isinstance(keyframe, str):
            k = self.mujoco.mj_name2id(mj, self.mujoco.mjtObj.mjOBJ_KEY, keyframe)
            if k < 0:
                raise ConfigError(f"{self.label}: no keyframe named {keyframe!r}")
        else:
            k = int(keyframe)
            if not 0 <= k < mj.nkey:
                raise ConfigError(f"{self.label}: keyframe index {keyframe} is outside [0, {mj.nkey})")
        return np.array(mj.key_qpos[k], dtype=float)

    def contact_pairs(self, chosen) -> list[tuple[int, int]]:
        """Geom pairs that MuJoCo's collision filter would test, one of them moved by ``chosen``."""
        mj = self.mj
        if self.disabled("CONTACT", "CONSTRAINT"):
            return []
        moved = self.moved_bodies(chosen)
        filter_parent = not self.disabled("FILTERPARENT")
        excluded = {int(s) for s in mj.exclude_signature[: mj.nexclude]}
        pairs = [(int(mj.pair_geom1[p]), int(mj.pair_geom2[p])) for p in range(mj.npair)]
        pairs = [(g1, g2) for g1, g2 in pairs if {int(mj.geom_bodyid[g1]), int(mj.geom_bodyid[g2])} & moved]
        weld, parent = mj.body_weldid, mj.body_parentid
        for g1 in range(mj.ngeom):
            for g2 in range(g1 + 1, mj.ngeom):
                b1, b2 = int(mj.geom_bodyid[g1]), int(mj.geom_bodyid[g2])
                if not {b1, b2} & moved:
                    continue
                w1, w2 = int(weld[b1]), int(weld[b2])
                if w1 == w2:
                    continue
                if filter_parent and w1 and w2 and (w1 == weld[parent[w2]] or w2 == weld[parent[w1]]):
                    continue
                if not (mj.geom_contype[g1] & mj.geom_conaffinity[g2] or mj.geom_contype[g2] & mj.geom_conaffinity[g1]):
                    continue
                lo, hi = min(b1, b2), max(b1, b2)
                if (lo << 16) + hi in excluded:  # MuJoCo's signature of an <exclude> body pair
                    continue
                pairs.append((g1, g2))
        return pairs

    def check_contacts(self, chosen, contacts: str) -> list[str]:
        pairs = self.contact_pairs(chosen)
        if not pairs:
            return []
        mj = self.mj
        shown = "; ".join(f"geom {self.geom_name(g1)!r} (body {self.body_name(mj.geom_bodyid[g1])!r}) and "
                          f"geom {self.geom_name(g2)!r} (body {self.body_name(mj.geom_bodyid[g2])!r})"
                          for g1, g2 in pairs[:3])
        more = f" and {len(pairs) - 3} more pair(s)" if len(pairs) > 3 else ""
        if contacts == "refuse":
            raise ConfigError(
                f"{self.label}: contacts could act: {shown}{more} can touch (contype/conaffinity), and smcjax "
                f"computes no contact forces.  Pass contacts='disable' to turn contacts off (bodies then pass "
                f"through each other and the floor: results hold only for motions that touch nothing)")
        return [f"contacts disabled ({len(pairs)} geom pair(s) could touch, e.g. {shown}): bodies pass "
                f"through each other"]

    def check_frictionloss(self, chosen, frictionloss: str) -> list[str]:
        mj = self.mj
        rough = [j for j in chosen if mj.dof_frictionloss[mj.jnt_dofadr[j]] > 0]
        if not rough:
            return []
        names = ", ".join(f"{self.joint_name(j)} ({mj.dof_frictionloss[mj.jnt_dofadr[j]]:g})" for j in rough)
        if frictionloss == "refuse":
            raise ConfigError(
                f"{self.label}: joint(s) {names} have dry friction (frictionloss), a constraint force that smcjax "
                f"does not compute.  Pass frictionloss='ignore' to model the arm without it")
        return [f"dry friction (frictionloss) left out on {names}"]

    def check_limits(self, chosen, qpos_ref, limits: str) -> tuple[tuple[float, float] | None, ...]:
        mj = self.mj
        bounds = []
        for j in chosen:
            limited = bool(mj.jnt_limited[j]) and not self.disabled("LIMIT", "CONSTRAINT")
            lo, hi = (float(x) for x in mj.jnt_range[j])
            bounds.append((lo, hi) if limited else None)
            if not limited or limits == "ignore":
                continue
            name = self.joint_name(j)
            if limits == "refuse":
                raise ConfigError(f"{self.label}: joint {name!r} is limited to [{lo:g}, {hi:g}] and smcjax does not "
                                  f"enforce limits; pass limits='check' (checks the start) or 'ignore'")
            q = float(qpos_ref[mj.jnt_qposadr[j]])
            if not lo < q < hi:
                raise ConfigError(f"{self.label}: joint {name!r} starts at {q:g}, outside or on its range "
                                  f"[{lo:g}, {hi:g}]: the limit would act from the start")
        if any(b is not None for b in bounds) and limits == "check":
            self.notes.append("joint limits are not enforced during the motion (check with limit_violation)")
        return tuple(bounds)

    def parameter_table(self, chosen) -> tuple[tuple[str, str, int], ...]:
        mj = self.mj
        bodies = sorted(b for b in self.moved_bodies(chosen) if mj.body_mass[b] > 0)
        table = [(f"mass:{self.body_name(b)}", "mass", b) for b in bodies]
        table += [(f"damping:{self.joint_name(j)}", "damping", int(mj.jnt_dofadr[j])) for j in chosen]
        table += [(f"armature:{self.joint_name(j)}", "armature", int(mj.jnt_dofadr[j])) for j in chosen]
        table.append(("gravity", "gravity", 0))
        return tuple(table)


__all__ = ["ACTUATION_OPTIONS", "CONTACT_OPTIONS", "DYNAMICS_OPTIONS", "FRICTIONLOSS_OPTIONS", "HINGE",
           "LIMIT_OPTIONS", "PARAMETER_KINDS", "SLIDE", "MjcfSystem", "import_mujoco", "mujoco_available"]
