"""Any system as a CLI ``SYSTEM``: a paper name, an MJCF file, ``package.module:attribute`` or a study file.

:func:`resolve_system` turns a ``SYSTEM`` string into an example object with everything the
command line and the studies use of :class:`~smcjax.systems.registry.PaperExample` (a
:class:`SystemExample` *is* one, with a default spread and a description added):

* ``spherical-pendulum``, ``triple-pendulum``: the paper's examples;
* ``arm.xml`` (a path): :func:`mjcf_example` with its defaults — the end effector (last site,
  else deepest body) draws a circle through its start, matrix SMC, every mass +20 % in the
  actual system;
* ``package:path/to/model.xml``: an MJCF file shipped inside an installed package
  (``gymnasium:envs/mujoco/assets/reacher.xml``);
* ``package.module:attribute``: a :class:`PaperExample`, or a function of no arguments that
  returns one (:func:`make_example` builds one from a ``build(nominal, actual)`` function);
* ``study.toml``: a study file holding all of it (:func:`load_study`; format in its docstring).

A resolved example is remembered under its ``name``, so the studies can look it up again by name.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import functools
import importlib
import importlib.util
import math
import os
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from smcjax.closedloop.implementation import Implementation
from smcjax.errors import ConfigError
from smcjax.model.constraints import Constraint
from smcjax.model.fecm import constraint_force
from smcjax.model.problem import CHECK_COMPILER_OPTIONS, TrackingProblem
from smcjax.systems.mjcf import HINGE, MjcfSystem
from smcjax.systems.registry import PAPER_EXAMPLES, PaperExample, get_example
from smcjax.systems.study_schema import (
    IMPLEMENTATION_KEYS,
    SIMULATION_KEYS,
    STUDY_KEYS,
    SYSTEM_KEYS,
    TASK_KEYS,
    TASK_KINDS,
    check_corners,
    check_physical,
    check_study,
)
from smcjax.systems.task_space import (
    Circle,
    FixedPoint,
    FixedRotation,
    JointSinusoid,
    JointSpline,
    KinematicChain,
    chain_pose_at,
    default_circle,
    end_effector,
    joint_space_constraint,
    task_space_constraint,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

#: the attributes of an example that ``smcjax run/sweep/tune`` read
EXAMPLE_ATTRIBUTES = ("name", "section", "coordinates", "unit", "nominal_params", "actual_params",
                      "default_controller", "gains", "gains_source", "t1", "dt", "rtol", "atol",
                      "actual_keys", "problem")
#: the default actual system of an MJCF example: every mass this much heavier (the "+20 % mass" draw)
DEFAULT_MASS_ERROR = 0.2
#: the default relative spreads of an MJCF example (``smcjax sweep``/``tune``); patterns match names
DEFAULT_MJCF_SPREAD = {"mass:*": 0.2, "damping:*": 0.2}
_MODULE_SPEC = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*$")
_PACKAGE_FILE = re.compile(r"^([A-Za-z_][\w]*(?:\.[A-Za-z_][\w]*)*):(.+\.(?:xml|toml))$")


@dataclasses.dataclass(frozen=True)
class SystemExample(PaperExample):
    """A user's system as a CLI ``SYSTEM``: a :class:`PaperExample` plus the spread its sweeps and
    tuning draw from by default (``default_spread``, parameter -> relative half-width), the SYSTEM
    spec that reproduces it in another process (``source``: the study file, MJCF file or
    ``module:attribute``) and a one-paragraph ``description``."""

    default_spread: Mapping[str, float] = dataclasses.field(default_factory=dict)
    source: str = ""
    description: str = ""
    #: the task as resolved (kind, point, axes, radius, period, ...; ``smcjax describe``)
    task: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    #: the MJCF system (nominal parameters) behind the example, None for other examples
    system: Any = None
    #: the digital implementation of a study file's ``[implementation]`` table (None: continuous)
    implementation: Any = None


# ----------------------------------------------------------------------------------------------
# resolving a SYSTEM string
# ----------------------------------------------------------------------------------------------

_RESOLVED: dict[str, PaperExample] = {}  # name -> example, for look-ups by name
_BY_SPEC: dict[tuple, PaperExample] = {}  # (kind, absolute path or spec, mtime, x64) -> example


def resolve_system(spec: str) -> PaperExample:
    """The example a ``SYSTEM`` string names (see the module docstring); a clear error otherwise.

    Files are loaded once per path, modification time and float width (``jax_enable_x64``: MJX
    arrays take the width in force when the model is loaded, so enable float64 first); the
    example is remembered by name.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"SYSTEM must be a non-empty string, got {spec!r}")
    spec = spec.strip()
    if spec in PAPER_EXAMPLES:
        return get_example(spec)
    if spec in _RESOLVED:
        return _RESOLVED[spec]
    m = _PACKAGE_FILE.match(spec)
    if m and not os.path.exists(spec):
        return resolve_system(package_file(m.group(1), m.group(2)))
    lower = spec.lower()
    if lower.endswith((".xml", ".mjcf", ".toml")):
        if not os.path.isfile(spec):
            raise ConfigError(f"SYSTEM {spec!r}: no such file")
        path = os.path.abspath(spec)
        key = ("file", path, os.path.getmtime(path), os.path.getsize(path), bool(jax.config.jax_enable_x64))
        if key not in _BY_SPEC:
            _BY_SPEC[key] = load_study(path) if lower.endswith(".toml") else mjcf_example(path)
        return _remember(_BY_SPEC[key])
    if _MODULE_SPEC.match(spec):
        key = ("module", spec, None, bool(jax.config.jax_enable_x64))
        if key not in _BY_SPEC:
            _BY_SPEC[key] = example_from_module(spec)
        return _remember(_BY_SPEC[key])
    raise ConfigError(
        f"unknown system {spec!r}; give one of: {', '.join(PAPER_EXAMPLES)}, an MJCF file (.xml), "
        f"package:path/model.xml, a study file (.toml) or package.module:attribute")


def _remember(example: PaperExample) -> PaperExample:
    known = PAPER_EXAMPLES.get(example.name)
    if known is not None and known is not example:
        _check_name(example.name)
    _RESOLVED[example.name] = example
    return example


def _check_name(name) -> None:
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"an example needs a non-empty name, got {name!r}")
    if name in PAPER_EXAMPLES:
        raise ConfigError(f"system name {name!r} is taken by the paper's example; choose another name")


def package_file(package: str, relative: str) -> str:
    """The path of a file inside an installed package (without importing the package)."""
    try:
        found = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        found = None
    if found is None or not found.submodule_search_locations:
        raise ConfigError(f"SYSTEM {package}:{relative}: package {package!r} is not installed")
    for root in found.submodule_search_locations:
        path = os.path.join(root, relative)
        if os.path.isfile(path):
            return path
    raise ConfigError(f"SYSTEM {package}:{relative}: package {package!r} has no file {relative!r}")


def example_from_module(spec: str) -> PaperExample:
    """``package.module:attribute``: an example, or a function of no arguments returning one."""
    module_name, _, attribute = spec.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as err:
        raise ConfigError(f"SYSTEM {spec}: cannot import {module_name!r} ({err})") from None
    except Exception as err:  # noqa: BLE001 - a user's module (a SyntaxError, an error at import): say which
        raise ConfigError(f"SYSTEM {spec}: importing {module_name!r} failed ({_describe_error(err)})") from None
    for part in attribute.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"SYSTEM {spec}: {module_name} has no attribute {attribute!r}")
        obj = getattr(obj, part)
    if callable(obj) and not isinstance(obj, PaperExample):
        try:
            obj = obj()
        except ConfigError as err:
            raise ConfigError(f"SYSTEM {spec}: {err}") from None
        except Exception as err:  # noqa: BLE001 - a user's function: it must take no arguments and return an example
            raise ConfigError(f"SYSTEM {spec}: calling {attribute}() failed ({_describe_error(err)}); it must take "
                              f"no arguments and return a smcjax.systems.PaperExample") from None
    obj = check_example(obj, spec)
    if isinstance(obj, SystemExample) and not obj.source:
        obj = dataclasses.replace(obj, source=spec)
    return obj


def _describe_error(err: BaseException) -> str:
    """``SyntaxError: invalid syntax (mod.py, line 3)``: the type and message of a user's error, one line."""
    return f"{type(err).__name__}: {err}".splitlines()[0]


def check_example(obj, spec: str = "SYSTEM") -> PaperExample:
    """Refuse an object that lacks what the command line uses of an example."""
    missing = [a for a in EXAMPLE_ATTRIBUTES if not hasattr(obj, a)]
    if missing:
        raise ConfigError(f"{spec}: {type(obj).__name__} is not an example (missing {', '.join(missing)}); "
                          f"return a smcjax.systems.PaperExample, e.g. from smcjax.systems.make_example")
    if not callable(obj.problem):
        raise ConfigError(f"{spec}: the example's problem is not callable")
    return obj


# ----------------------------------------------------------------------------------------------
# examples from Python
# ----------------------------------------------------------------------------------------------


def make_example(name: str, build: Callable[[Mapping, Mapping], TrackingProblem], nominal: Mapping[str, float],
                 actual: Mapping[str, float] | None = None, *, gains: Mapping[str, Mapping[str, float]] | None = None,
                 default_controller: str = "matrix-smc", coordinates: Sequence[str] | None = None,
                 unit: str = "", t1: float = 1.0, dt: float | None = None, rtol: float | None = 1e-6,
                 atol: float | None = 1e-9, spread: Mapping[str, float] | None = None,
                 gains_source: Mapping[str, str] | None = None, section: str = "user",
                 source: str = "", description: str = "") -> SystemExample:
    """A :class:`SystemExample` from ``build(nominal, actual) -> TrackingProblem`` and numbers.

    ``nominal``/``actual`` name every uncertain parameter (the actual draw defaults to the
    nominal values); ``build`` must accept traced values (it runs inside ``jax.vmap`` for sweeps).
    Stepping: adaptive ``rtol``/``atol`` by default (give ``dt`` and ``rtol=atol=None`` for a fixed step).
    """
    _check_name(name)
    nominal = {k: float(v) for k, v in nominal.items()}
    actual = {**nominal, **{k: float(v) for k, v in (actual or {}).items()}}
    unknown = sorted(set(actual) - set(nominal))
    if unknown:
        raise ConfigError(f"{name}: actual parameter(s) {', '.join(unknown)} have no nominal value")
    gains = {"none": {}, **{k: dict(v) for k, v in (gains or {}).items()}}
    if default_controller not in gains:
        raise ConfigError(f"{name}: no gains for the default controller {default_controller!r}; "
                          f"gains are given for: {', '.join(gains)}")
    if coordinates is None:
        n = build(nominal, nominal).n
        coordinates = tuple(f"q{i + 1}" for i in range(n))
    return SystemExample(
        name=name, section=section, coordinates=tuple(coordinates), unit=unit, nominal_params=nominal,
        actual_params=actual, default_controller=default_controller, gains=gains,
        gains_source=dict(gains_source or {k: "user" for k in gains if k != "none"}), t1=float(t1),
        dt=dt, rtol=rtol, atol=atol, _build=build, default_spread=dict(spread or {}), source=source,
        description=description)


def expand_patterns(values: Mapping[str, float] | None, names: Sequence[str], what: str) -> dict[str, float]:
    """``{"mass:*": 0.2}`` -> one entry per matching name (glob patterns; later keys win)."""
    out: dict[str, float] = {}
    for key, value in (values or {}).items():
        matches = [n for n in names if fnmatch.fnmatchcase(n, key)]
        if not matches:
            raise ConfigError(f"{what}: {key!r} matches no parameter; parameters: {', '.join(names)}")
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{what} {key}: {value!r} is not a number") from None
        if not math.isfinite(number):
            raise ConfigError(f"{what} {key}: must be finite, got {value!r}")
        out.update(dict.fromkeys(matches, number))
    return out


# ----------------------------------------------------------------------------------------------
# MJCF examples
# ----------------------------------------------------------------------------------------------

_SYSTEM_KEYS = tuple(k for k in SYSTEM_KEYS if k != "mjcf")
_TASK_KEYS = TASK_KEYS
#: [task] keys of the task-space kinds and of kind = "joints"
_POINT_ONLY = ("point", "radius", "plane", "center", "axes", "orientation", "kinematics", "target")
_JOINTS_ONLY = ("joints", "amplitude", "phase", "times", "waypoints")


def mjcf_example(path: str, *, name: str | None = None, system_options: Mapping[str, Any] | None = None,
                 q0: Sequence[float] | None = None, qd0: Sequence[float] | None = None,
                 task: Mapping[str, Any] | Constraint | None = None, nominal: Mapping[str, float] | None = None,
                 actual: Mapping[str, float] | None = None, actual_factor: Mapping[str, float] | None = None,
                 spread: Mapping[str, float] | None = None, controller: str = "matrix-smc",
                 gains: Mapping[str, Mapping[str, float]] | None = None,
                 t1: float = 2.0, dt: float | None = None, rtol: float | None = 1e-6,
                 atol: float | None = 1e-9, description: str = "", source: str | None = None,
                 label: str | None = None) -> SystemExample:
    """An MJCF robot as an example (what ``smcjax run arm.xml`` simulates).

    * ``system_options``: :meth:`MjcfSystem.from_model`'s options (joints, lock, actuation,
      contacts, limits, frictionloss, keyframe, dynamics); ``q0``/``qd0``: the initial state (default: the
      keyframe ``home`` or ``qpos0``, at rest).
    * ``task``: a :class:`~smcjax.model.constraints.Constraint`, or a table (:func:`task_constraint`);
      default: the end effector draws a circle through its start (:func:`default_circle`).
    * ``nominal``/``actual``/``spread``: parameter values and relative spreads, keys may be glob
      patterns (``"mass:*"``); ``actual_factor``: the actual values as multiples of the nominal ones
      (applied before ``actual``).  Default actual system (neither given): every mass +20 %;
      default spread: ±20 % on masses and damping.
    * ``gains``: per controller; matrix-smc's defaults come from :func:`matrix_smc_gains`.
    * ``source``: the SYSTEM spec that reproduces the example (default: the MJCF path); ``label``: how
      messages name where the values came from (a study file: ``study file PATH``; default: the MJCF path).
    * Physical checks: masses > 0, damping and armature >= 0 at the nominal and actual values and at
      both ends of every spread (:mod:`smcjax.systems.study_schema`), so M stays positive definite.
    * Stepping: adaptive (``rtol`` 1e-6, ``atol`` 1e-9) by default; ``smcjax sweep``'s auto engine is
      then the adaptive kernel with :func:`smcjax.batch.adaptive.choose_method`'s method (``smcjax
      describe`` says which).
    * matrix-smc's default gains are derived when first read (:class:`DerivedGains`), not at load.
    """
    name = name or os.path.splitext(os.path.basename(path))[0]
    _check_name(name)
    options = dict(system_options or {})
    bad = sorted(set(options) - set(_SYSTEM_KEYS))
    if bad:
        raise ConfigError(f"{path}: unknown system option(s) {', '.join(bad)}; allowed: {', '.join(_SYSTEM_KEYS)}")
    joints = options.pop("joints", None)
    base = MjcfSystem.from_xml(path, joints, q0=q0, **options)
    q0_ = base.q0
    qd0_ = jnp.zeros(base.n) if qd0 is None else jnp.asarray(qd0, dtype=float)
    if qd0_.shape != (base.n,):
        raise ConfigError(f"{path}: qd0 must hold {base.n} values (one per joint: {', '.join(base.joint_names)})")
    if isinstance(task, Constraint):
        constraint, task_info = task, {"kind": "constraint", "constraint": type(task).__name__}
    else:
        try:
            constraint, task_info = task_and_summary(base, task, q0_)
        except ConfigError as err:  # "[task] radius: ..." -> "study file PATH [task] radius: ..."
            raise (ConfigError(f"{label or path} {err}") if str(err).startswith("[task]") else err) from None
        if qd0 is None and "start_velocity" in task_info:  # a joint reference: start on it, velocity too
            qd0_ = qd0_.at[np.asarray([base.joint_names.index(n) for n in task_info["joints"]])].set(
                jnp.asarray(task_info["start_velocity"]))
    names = base.parameter_names
    label = label or path
    nom = {**base.parameters(), **expand_patterns(nominal, names, f"{label} [nominal]")}
    if actual is None and actual_factor is None:
        act = {**nom, **{k: v * (1 + DEFAULT_MASS_ERROR) for k, v in nom.items() if k.startswith("mass:")}}
    else:
        factors = expand_patterns(actual_factor, names, f"{label} [actual_factor]")
        act = {**{k: v * factors.get(k, 1.0) for k, v in nom.items()},
               **expand_patterns(actual, names, f"{label} [actual]")}
    spread_ = expand_patterns(DEFAULT_MJCF_SPREAD if spread is None else spread, names, f"{label} [spread]")
    check_physical(label, "nominal", nom)
    check_physical(label, "actual", act)
    check_corners(label, nom, spread_)

    q0_np, qd0_np = np.asarray(q0_), np.asarray(qd0_)

    def build(nominal_values, actual_values) -> TrackingProblem:
        # q0 made here, like the paper's examples: under a trace (jit, vmap, eval_shape) it is then a
        # tracer too, and TrackingProblem skips its concrete-value checks instead of failing in them
        return TrackingProblem(nominal=base.with_parameters(nominal_values),
                               actual=base.with_parameters(actual_values), constraint=constraint,
                               q0=jnp.asarray(q0_np), qd0=jnp.asarray(qd0_np))

    all_gains = {k: dict(v) for k, v in (gains or {}).items()}
    gains_from = {k: "study file" for k in all_gains}
    derived = {}
    if controller == "matrix-smc" and "matrix-smc" not in all_gains:
        derived["matrix-smc"] = lambda: matrix_smc_design(build, nom, spread_, t1)
        all_gains["matrix-smc"] = {}  # placeholder for make_example's check; derived on first use
        gains_from["matrix-smc"] = MATRIX_SMC_GAINS_SOURCE
    if "adaptive-matrix-smc" not in all_gains:  # issue 23: needs no Γ or λ_M, so nothing to derive
        all_gains["adaptive-matrix-smc"] = dict(ADAPTIVE_MATRIX_SMC_GAINS)
        gains_from["adaptive-matrix-smc"] = "smcjax choice (matrix-smc's B, K, ε, η; Γ̂ adapted from 1 N)"
    unit = "rad" if all(_is_hinge(base, j) for j in base.joint_ids) else ""
    example = make_example(
        name, build, nom, act, gains=all_gains, default_controller=controller, coordinates=base.joint_names,
        unit=unit, t1=t1, dt=dt, rtol=rtol, atol=atol, spread=spread_, gains_source=gains_from, section="MJCF",
        source=source or os.path.abspath(path), description=description or base.describe())
    return dataclasses.replace(example, gains=DerivedGains(
        {k: v for k, v in example.gains.items() if k not in derived}, derived), task=task_info, system=base)


class DerivedGains(Mapping):
    """Gains per controller, some derived from the model on first use (not when the file loads).

    ``given``: controller -> gains; ``derived``: controller -> a function of no arguments returning
    ``(gains, design)`` (:func:`matrix_smc_design`), called once, when that controller's gains are
    first read; :meth:`design` returns the numbers behind them (``{}`` for given gains).
    """

    def __init__(self, given: Mapping[str, Mapping[str, float]], derived: Mapping[str, Callable[[], tuple]]):
        self._given = {k: dict(v) for k, v in given.items()}
        self._derived = dict(derived)
        self._designs: dict[str, dict] = {}

    def __getitem__(self, name: str) -> dict[str, float]:
        if name not in self._given and name in self._derived:
            gains, design = self._derived[name]()
            self._given[name], self._designs[name] = dict(gains), dict(design)
        return self._given[name]

    def __iter__(self):
        return iter([*self._given, *(k for k in self._derived if k not in self._given)])

    def __len__(self) -> int:
        return len(set(self._given) | set(self._derived))

    def is_derived(self, name: str) -> bool:
        """Whether ``name``'s gains are derived from the model (not given)."""
        return name in self._derived

    def design(self, name: str) -> dict:
        """The numbers behind ``name``'s derived gains (computes them if needed); ``{}`` for given gains."""
        if name in self._derived:
            self[name]
        return dict(self._designs.get(name, {}))

    def __repr__(self) -> str:
        pending = [k for k in self._derived if k not in self._given]
        return f"DerivedGains({self._given!r}, pending={pending})"


def _is_hinge(system: MjcfSystem, j: int) -> bool:
    return int(np.asarray(system.model.jnt_type)[j]) == HINGE


def task_constraint(system: MjcfSystem, task: Mapping[str, Any] | None, q0) -> Constraint:
    """A requirement from a table (a study file's ``[task]``); :func:`task_and_summary`'s constraint."""
    return task_and_summary(system, task, q0)[0]


def task_and_summary(system: MjcfSystem, task: Mapping[str, Any] | None, q0) -> tuple[Constraint, dict[str, Any]]:
    """A requirement from a table (a study file's ``[task]``) and what it resolved to (for describe).

    Task space (a point of the robot):

    * ``point``: site or body (default: :func:`~smcjax.systems.task_space.end_effector`);
    * ``kind = "circle"`` (default): ``radius`` (m), ``period`` (s, default 2), optional ``plane``
      = [u, v] and ``center`` (default: the circle passes through the start);
      ``kind = "hold"``: keep the start position (or ``target = [x, y, z]``);
      ``kind = "function"``: ``reference = "package.module:function"``, r(t) -> (3,);
    * ``axes``: "xyz", "xz", ... (default: from the rank of ∂p/∂q at q0, see ``default_circle``);
    * ``orientation = "hold"``: also keep the start orientation (3 more rows);

    Joint space, ``kind = "joints"`` (q[joints] = q_r(t), one row per joint; ``joints`` default: all):

    * a sinusoid per joint about q₀: ``amplitude`` (rad or m; a number or one per joint), ``period``
      (s, default 2), ``phase`` (rad, default 0): q_r = q₀ + a (sin(2π t/T + φ) − sin φ);
    * or a spline: ``times = [t0, ...]`` (increasing, from 0) and ``waypoints = [[q...], ...]`` (one row
      per time, one value per joint): a clamped cubic spline (zero velocity at the ends);
    * or ``reference = "package.module:function"``: q_r(t) -> (number of joints,), traceable by JAX.

    Without ``[initial] qd0``, a joint reference starts on itself: q̇₀ = q̇_r(0) for its joints (at rest
    for the others).  Both: ``alpha``, ``beta``: Eq. (10)'s gains (default 20, 100); ``kinematics``: "chain" or "mjx".
    """
    task = dict(task or {})
    bad = sorted(set(task) - set(_TASK_KEYS))
    if bad:
        raise ConfigError(f"[task]: unknown key(s) {', '.join(bad)}; allowed: {', '.join(_TASK_KEYS)}")
    kind = task.get("kind", "circle")
    if kind not in TASK_KINDS:
        raise ConfigError(f"[task] kind must be one of {', '.join(TASK_KINDS)}; got {kind!r}")
    alpha, beta = _positive(task, "alpha", 20.0), _positive(task, "beta", 100.0)
    if kind == "joints":
        return _joint_task(system, task, q0, alpha, beta)
    wrong = sorted(set(task) & set(_JOINTS_ONLY))
    if wrong:
        raise ConfigError(f"[task] {', '.join(wrong)}: only for kind = \"joints\" (kind is {kind!r})")
    point = task.get("point") or end_effector(system)
    p0, R0 = (np.asarray(x) for x in chain_pose_at(KinematicChain.of(system, point), jnp.asarray(q0, dtype=float)))
    axes = task.get("axes")
    summary: dict[str, Any] = {"kind": kind, "point": point}
    if kind == "circle":
        circle, default_axes = default_circle(system, point, q0, radius=task.get("radius"),
                                              period=float(task.get("period", 2.0)), plane=task.get("plane"))
        if task.get("center") is not None:
            circle = Circle(center=np.asarray(task["center"], dtype=float), radius=circle.radius,
                            period=circle.period, u=circle.u, v=circle.v)
        reference = circle
        summary.update(radius=float(circle.radius), period=float(circle.period),
                       center=np.asarray(circle.center).tolist(), plane=[np.asarray(circle.u).tolist(),
                                                                         np.asarray(circle.v).tolist()])
    elif kind == "hold":
        reference = FixedPoint(np.asarray(task.get("target", p0), dtype=float))
        default_axes = "xyz"
        summary.update(target=np.asarray(reference.target).tolist())
    else:
        if not isinstance(task.get("reference"), str) or not _MODULE_SPEC.match(task["reference"]):
            raise ConfigError("[task] kind = 'function' needs reference = 'package.module:function'")
        reference = _import_attribute(task["reference"])
        default_axes = "xyz"
        summary.update(reference=task["reference"])
    orientation = task.get("orientation")
    if orientation not in (None, "hold"):
        raise ConfigError(f"[task] orientation must be 'hold' (keep the start orientation) or absent, "
                          f"got {orientation!r}")
    axes = default_axes if axes is None else axes
    summary.update(axes=axes if isinstance(axes, str) else np.asarray(axes).tolist(),
                   orientation=orientation or "free", alpha=alpha, beta=beta,
                   kinematics=task.get("kinematics", "chain"))
    return task_space_constraint(
        system, point, reference, axes=axes,
        orientation=None if orientation is None else FixedRotation(R0), alpha=alpha,
        beta=beta, kinematics=task.get("kinematics", "chain")), summary


def _positive(task: Mapping, key: str, default: float) -> float:
    try:
        value = float(task.get(key, default))
    except (TypeError, ValueError):
        raise ConfigError(f"[task] {key}: must be a number > 0, got {task.get(key)!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"[task] {key}: must be a finite number > 0, got {task.get(key)!r}")
    return value


def _per_joint(task: Mapping, key: str, default, m: int, names: Sequence[str], *, positive: bool = False):
    value = task.get(key, default)
    if value is None:
        raise ConfigError(f"[task] kind = \"joints\" needs {key} (a number or one per joint: {', '.join(names)}), "
                          "or times + waypoints (a spline), or reference = \"package.module:function\"")
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (m,)).copy()
    except (TypeError, ValueError):
        raise ConfigError(f"[task] {key}: a number or a list of {m} numbers (one per joint: {', '.join(names)}), "
                          f"got {value!r}") from None
    if not np.all(np.isfinite(arr)) or (positive and not np.all(arr > 0)):
        raise ConfigError(f"[task] {key}: must be finite{' and > 0' if positive else ''}, got {value!r}")
    return arr


def _joint_task(system: MjcfSystem, task: Mapping, q0, alpha: float, beta: float):
    """``kind = "joints"``: q[joints] follows a sinusoid, a spline or a function of t."""
    wrong = sorted(set(task) & set(_POINT_ONLY))
    if wrong:
        raise ConfigError(f"[task] {', '.join(wrong)}: not for kind = \"joints\" (a joint-space reference); "
                          f"its keys: {', '.join(_JOINTS_ONLY)}, period, reference, alpha, beta")
    names = task.get("joints", list(system.joint_names))
    if isinstance(names, str) or not all(isinstance(n, str) for n in names) or not names:
        raise ConfigError(f"[task] joints: a list of joint names among {', '.join(system.joint_names)}, got {names!r}")
    unknown = [n for n in names if n not in system.joint_names]
    if unknown or len(set(names)) != len(names):
        raise ConfigError(f"[task] joints: {', '.join(unknown) or 'a name given twice'}; allowed (each once): "
                          f"{', '.join(system.joint_names)}")
    index = [system.joint_names.index(n) for n in names]
    m, q0_ = len(index), np.asarray(q0, dtype=float)[index]
    summary: dict[str, Any] = {"kind": "joints", "joints": list(names), "alpha": alpha, "beta": beta}
    forms = [k for k in ("waypoints", "reference", "amplitude") if k in task]
    if len(forms) > 1:
        raise ConfigError(f"[task] kind = \"joints\": give one of amplitude (sinusoid), times + waypoints (spline) "
                          f"or reference (function of t), got {', '.join(forms)}")
    if "waypoints" in task or "times" in task:
        reference = _joint_spline(task, m, names)
        summary.update(form="spline", times=np.asarray(reference.times).tolist(),
                       waypoints=np.asarray(reference.values).tolist())
    elif "reference" in task:
        if not isinstance(task["reference"], str) or not _MODULE_SPEC.match(task["reference"]):
            raise ConfigError("[task] reference: 'package.module:function', a function of t returning "
                              f"{m} joint values")
        reference = _import_attribute(task["reference"])
        try:
            shape = jax.eval_shape(reference, jnp.asarray(0.0)).shape
        except Exception as err:  # noqa: BLE001 - a user's function: say what failed, with its message
            raise ConfigError(f"[task] reference {task['reference']}: calling it with t = 0.0 failed ({err})") from None
        if shape != (m,):
            raise ConfigError(f"[task] reference {task['reference']}: returns shape {shape}, expected ({m},) "
                              f"(one value per joint: {', '.join(names)})")
        summary.update(form="function", reference=task["reference"])
    else:
        amplitude = _per_joint(task, "amplitude", None, m, names)
        period = _per_joint(task, "period", 2.0, m, names, positive=True)
        phase = _per_joint(task, "phase", 0.0, m, names)
        reference = JointSinusoid(q0=q0_, amplitude=amplitude, period=period, phase=phase)
        summary.update(form="sinusoid about q0", amplitude=amplitude.tolist(), period=period.tolist(),
                       phase=phase.tolist())
    summary["start_velocity"] = np.asarray(jax.jacfwd(reference)(jnp.asarray(0.0)), dtype=float).tolist()
    return joint_space_constraint(reference, index, alpha=alpha, beta=beta), summary


def _joint_spline(task: Mapping, m: int, names: Sequence[str]) -> JointSpline:
    times, points = task.get("times"), task.get("waypoints")
    if times is None or points is None:
        raise ConfigError("[task] a joint spline needs both times = [t0, t1, ...] (s) and waypoints = [[...], ...]")
    try:
        t = np.asarray(times, dtype=float)
        y = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError("[task] times must be a list of numbers and waypoints a list of lists of numbers") from None
    if t.ndim != 1 or t.size < 2 or not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0) or t[0] != 0:
        raise ConfigError(f"[task] times: at least 2 finite, strictly increasing times starting at 0, got {times!r}")
    if y.shape != (t.size, m) or not np.all(np.isfinite(y)):
        raise ConfigError(f"[task] waypoints: {t.size} rows (one per time) of {m} finite values (one per joint: "
                          f"{', '.join(names)}), got shape {y.shape}")
    return JointSpline.through(t, y)


def _import_attribute(spec: str):
    module_name, _, attribute = spec.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in attribute.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"[task] reference {spec}: cannot import it ({err})") from None
    except Exception as err:  # noqa: BLE001 - a user's module (a SyntaxError, an error at import): say which
        raise ConfigError(f"[task] reference {spec}: importing it failed ({_describe_error(err)})") from None
    if not callable(obj):
        raise ConfigError(f"[task] reference {spec}: is a {type(obj).__name__}, not a function of t")
    return obj


#: Γ = GAMMA_MARGIN × the largest ‖δq̈‖∞ found along the nominal task over the spread's corners
GAMMA_MARGIN: float = 1.5
#: λ_M = LAMBDA_MARGIN × the largest λ_max(M_a) found along the nominal task over the spread's corners
LAMBDA_MARGIN: float = 1.5
#: at most this many corners of the spread's box are evaluated (all 2^d when 2^d <= it)
CORNER_LIMIT: int = 64
#: points of the nominal motion at which the corners are evaluated (t0 .. t1, evenly spaced)
GAIN_SAMPLES: int = 41
#: fixed RK4 steps of the nominal motion between two samples (doubled, up to 3 times, if it is not finite)
GAIN_SUBSTEPS: int = 10
#: the fixed gains of the default matrix SMC
MATRIX_SMC_FIXED = {"b": 10.0, "k": 5.0, "eps": 0.05, "eta": 0.0}
#: default gains of adaptive-matrix-smc on an MJCF robot (issue 23): B, K, ε, η of matrix-smc, Γ̂ from 1 (N or N m)
ADAPTIVE_MATRIX_SMC_GAINS = {**MATRIX_SMC_FIXED, "gamma0": 1.0, "adapt_rate": 1e3, "gamma_max": 1e3}

MATRIX_SMC_GAINS_SOURCE = (
    f"smcjax choice: Γ = {GAMMA_MARGIN:g} × max ‖δq̈‖∞ (Eqs. (20)-(21)) and λ_M = {LAMBDA_MARGIN:g} × max "
    f"λ_max(M_a) (Eq. (41)), both over {GAIN_SAMPLES} points of the nominal FECM motion t0..t1 (fixed-step RK4) "
    f"and the spread's corners (all 2^d, or {CORNER_LIMIT} of them: the two uniform extremes, masses up/damping "
    f"down and the reverse, then seeded random ones); Γ at least 1; B = 10, K = 5, ε = 0.05, η = 0")


def spread_corners(nominal: Mapping[str, float], spread: Mapping[str, float],
                   limit: int = CORNER_LIMIT) -> list[dict[str, float]]:
    """Corners of the box nominal × (1 ± spread): all 2^d of them when 2^d <= ``limit``, else ``limit``
    of them (all up, all down, masses/armature up with damping down and the reverse, then random sign
    patterns from a fixed seed).  A parameter without spread keeps its nominal value."""
    names = [k for k in nominal if spread.get(k, 0.0) != 0.0]
    d = len(names)
    if 2 ** d <= limit:
        signs = [[(c >> i) & 1 for i in range(d)] for c in range(2 ** d)]
    else:
        heavy = [int(k.startswith(("mass:", "armature:"))) for k in names]
        signs = [[1] * d, [0] * d, heavy, [1 - h for h in heavy]]
        rng = np.random.default_rng(0)
        while len(signs) < limit:
            signs.append(rng.integers(0, 2, d).tolist())
    out = []
    for pattern in signs:
        corner = dict(nominal)
        for k, up in zip(names, pattern, strict=True):
            corner[k] = nominal[k] * (1 + spread[k] if up else 1 - spread[k])
        out.append(corner)
    return out


def matrix_smc_design(build, nominal: Mapping[str, float], spread: Mapping[str, float],
                      t1: float = 1.0) -> tuple[dict[str, float], dict[str, Any]]:
    """Default matrix-SMC gains of an MJCF example and how they were found (:data:`MATRIX_SMC_GAINS_SOURCE`).

    Returns ``(gains, design)``; ``design`` holds the numbers behind Γ and λ_M (``max_uncertainty``,
    ``max_mass_eigenvalue``, ``corners``, ``samples``, ``t1``, the margins).  One compiled call evaluates
    the nominal motion and every corner (:func:`_design_data`); the run checks Γ again on its own
    motion (Eq. (21), :func:`smcjax.closedloop.metrics.design_assumptions`).
    """
    corners = spread_corners(nominal, spread)
    stacked = {k: np.asarray([c[k] for c in corners], dtype=float) for k in nominal}
    nom = {k: np.asarray(v, dtype=float) for k, v in nominal.items()}
    substeps, data = GAIN_SUBSTEPS, None
    for _ in range(4):
        data = [np.asarray(x) for x in _design_data(build, nom, stacked, float(t1), GAIN_SAMPLES, substeps)]
        if np.all(np.isfinite(data[0])) and np.all(np.isfinite(data[1])):
            break
        substeps *= 2
    worst, lam = data
    if not (np.all(np.isfinite(worst)) and np.all(np.isfinite(lam))):
        raise ConfigError("default matrix-SMC gains: the nominal motion or a corner of the spread is not finite "
                          "along the task; give [controller.gains.matrix-smc] gamma and lambda_max in the study file")
    gamma = max(1.0, float(f"{GAMMA_MARGIN * float(worst.max()):.2g}"))
    lam_m = float(f"{LAMBDA_MARGIN * float(lam.max()):.3g}")
    gains = {"b": MATRIX_SMC_FIXED["b"], "k": MATRIX_SMC_FIXED["k"], "gamma": gamma, "eps": MATRIX_SMC_FIXED["eps"],
             "lambda_max": lam_m, "eta": MATRIX_SMC_FIXED["eta"]}
    design = {"max_uncertainty": float(worst.max()), "max_mass_eigenvalue": float(lam.max()),
              "worst_corner": {k: float(v) for k, v in corners[int(np.argmax(worst))].items()},
              "corners": len(corners), "samples": GAIN_SAMPLES, "t1": float(t1), "gamma_margin": GAMMA_MARGIN,
              "lambda_margin": LAMBDA_MARGIN, "rk4_steps": GAIN_SAMPLES * substeps}
    return gains, design


def matrix_smc_gains(build, nominal: Mapping[str, float], spread: Mapping[str, float],
                     t1: float = 1.0) -> dict[str, float]:
    """Default matrix-SMC gains of an MJCF example (:func:`matrix_smc_design`'s first value)."""
    return matrix_smc_design(build, nominal, spread, t1)[0]


def _design_data(build, nominal, corners, t1: float, samples: int, substeps: int):
    """(max ‖δq̈‖∞ per corner, max λ_max(M_a) per corner) along the nominal FECM motion, one jitted call."""
    return _design_data_jit(build, nominal, corners, jnp.asarray(t1), samples, jnp.asarray(substeps))


@functools.partial(eqx.filter_jit, compiler_options=CHECK_COMPILER_OPTIONS)
def _design_data_jit(build, nominal, corners, t1, samples, substeps):
    nominal = {k: jnp.asarray(v) for k, v in nominal.items()}
    problem = build(nominal, nominal)
    nom, constraint = problem.nominal, problem.constraint
    t0 = problem.t0
    h = (t1 - t0) / ((samples - 1) * substeps)

    def rate(t, y):  # the nominal FECM motion, Eq. (13); also returns a, M⁻¹, Q^c for Eq. (20)
        q, qd = y
        M, Q = nom.mass_matrix_and_forces(q, qd, t)
        M_inv = nom.inverse_of_mass_matrix(M, q, t)
        a = M_inv @ Q
        A, b = constraint.matrices(q, qd, t)
        Qc = constraint_force(M_inv, a, A, b)
        return (qd, a + M_inv @ Qc), (a, M_inv, Qc)

    coef = jnp.asarray([0.0, 0.5, 0.5, 1.0])
    weight = jnp.asarray([1.0, 2.0, 2.0, 1.0]) / 6.0
    zero_parts = jax.eval_shape(rate, problem.t0, (problem.q0, problem.qd0))[1]
    zero_parts = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), zero_parts)

    def rk4(k, carry):  # one step as a loop over the four stages: the nominal dynamics are traced once
        t, y, parts = carry

        def stage(i, acc):
            slope, total, parts = acc
            yi = jax.tree_util.tree_map(lambda y_, s: y_ + coef[i] * h * s, y, slope)
            ki, pi = rate(t + coef[i] * h, yi)
            first = (i == 0) & (k == 0)  # at the sample point itself: keep a, M⁻¹, Q^c there
            parts = jax.tree_util.tree_map(lambda new, old: jnp.where(first, new, old), pi, parts)
            return ki, jax.tree_util.tree_map(lambda tot, s: tot + weight[i] * s, total, ki), parts

        zero = jax.tree_util.tree_map(jnp.zeros_like, y)
        _, total, parts = jax.lax.fori_loop(0, 4, stage, (zero, zero, parts))
        return t + h, jax.tree_util.tree_map(lambda y_, s: y_ + h * s, y, total), parts

    def sample(carry, _):
        t, y = carry
        t_next, y_next, parts = jax.lax.fori_loop(0, substeps, rk4, (t, y, zero_parts))
        return (t_next, y_next), (t, y, parts)

    start = (jnp.asarray(t0, dtype=problem.q0.dtype), (problem.q0, problem.qd0))
    _, (ts, (qs, qds), (a_s, Minv_s, Qc_s)) = jax.lax.scan(sample, start, None, length=samples)

    def corner(values):
        act = build(nominal, values).actual

        def at(t, q, qd, a, M_inv, Qc):
            M_a, Q_a = act.mass_matrix_and_forces(q, qd, t)
            Ma_inv = act.inverse_of_mass_matrix(M_a, q, t)
            dqdd = (Ma_inv @ Q_a - a) + (Ma_inv - M_inv) @ Qc  # Eq. (20) on the nominal path (q_c = q)
            return jnp.max(jnp.abs(dqdd)), jnp.linalg.eigvalsh(M_a)[-1]

        du, lam = jax.vmap(at)(ts, qs, qds, a_s, Minv_s, Qc_s)
        return jnp.max(du), jnp.max(lam)

    return jax.vmap(corner)(corners)


# ----------------------------------------------------------------------------------------------
# study files (TOML)
# ----------------------------------------------------------------------------------------------

_STUDY_KEYS = STUDY_KEYS
#: keys of a study file's ``[implementation]`` table (the CLI's --sample-period ... options, and the
#: :class:`~smcjax.closedloop.implementation.Implementation` arguments)
_IMPLEMENTATION_KEYS = IMPLEMENTATION_KEYS
_SIMULATION_KEYS = SIMULATION_KEYS


def load_study(path: str) -> SystemExample:
    """A study file (TOML) as an example.  Every table is optional except ``[system]``'s ``mjcf``::

        name = "arm-circle"                  # default: the file name
        description = "..."
        [system]
        mjcf = "arm.xml"                     # relative to this file, or "package:path/arm.xml"
        joints = ["shoulder", "elbow"]       # and lock, actuation, contacts, limits, frictionloss, keyframe,
                                             # dynamics ("tree" | "mjx"; default: tree where it applies)
        [initial]
        q0 = [-0.3, 1.2]                     # qd0 = [...] (default: at rest)
        [task]                               # see task_constraint
        point = "hand"
        radius = 0.1
        period = 2.0
        [nominal]                            # parameter overrides; glob patterns allowed
        [actual_factor]                      # the single actual draw, as factors (default: masses x 1.2)
        "mass:*" = 1.2
        [actual]                             # or as absolute values (applied after the factors)
        "mass:upper_arm" = 1.3
        [spread]                             # default --spread of sweep/tune (relative half-widths)
        "mass:*" = 0.2
        [controller]
        default = "matrix-smc"
        [controller.gains.matrix-smc]        # default: matrix_smc_gains
        b = 10.0
        [simulation]
        t1 = 1.0                             # rtol, atol (adaptive, default 1e-6, 1e-9) or dt (fixed)
        [implementation]                     # a digital controller (default: continuous): the keys of the
        sample_period = 1e-3                 # CLI's --sample-period ... options: delay, noise = {q = 1e-5},
                                             # seed, velocity, quantization, force_limit, rate_limit, anti_windup

    Unknown tables or keys are refused (a typo never passes silently).
    """
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError, ValueError) as err:
        raise ConfigError(f"study file {path}: cannot read it as TOML ({err})") from None
    label = f"study file {path}"
    check_study(path, data)  # types, ranges and keys of every table, before the model is loaded
    system = dict(_table(label, data, "system"))
    mjcf = system.pop("mjcf", None)
    mjcf_path = study_mjcf_path(path, mjcf)
    initial = _table(label, data, "initial")
    _check_keys(f"{label} [initial]", initial, ("q0", "qd0"))
    controller = dict(_table(label, data, "controller"))
    _check_keys(f"{label} [controller]", controller, ("default", "gains"))
    simulation = _table(label, data, "simulation")
    _check_keys(f"{label} [simulation]", simulation, _SIMULATION_KEYS)
    stepping = _stepping(label, simulation)
    implementation = _implementation(label, _table(label, data, "implementation"))
    example = mjcf_example(
        mjcf_path, name=data.get("name") or os.path.splitext(os.path.basename(path))[0], system_options=system,
        q0=initial.get("q0"), qd0=initial.get("qd0"), task=_table(label, data, "task"),
        nominal=_table(label, data, "nominal"), actual=data.get("actual"), actual_factor=data.get("actual_factor"),
        spread=data.get("spread"),
        controller=controller.get("default", "matrix-smc"), gains=controller.get("gains"),
        t1=float(simulation.get("t1", 2.0)), description=str(data.get("description", "")),
        source=os.path.abspath(path), label=label, **stepping)
    return example if implementation is None else dataclasses.replace(example, implementation=implementation)


def _implementation(label: str, table: Mapping) -> Implementation | None:
    """A study file's ``[implementation]`` table (sample_period = 1e-3, delay, noise = {q = 1e-5}, ...)
    as an :class:`Implementation`; an empty table is the continuous loop."""
    if not table:
        return None
    _check_keys(f"{label} [implementation]", table, _IMPLEMENTATION_KEYS)
    if "sample_period" not in table:
        raise ConfigError(f"{label} [implementation]: give sample_period (s); the other keys refine it")
    noise = table.get("noise")
    if noise is not None and not isinstance(noise, Mapping):
        raise ConfigError(f"{label} [implementation]: noise must be a table like {{q = 1e-5, qd = 1e-3}}")
    try:
        return Implementation(**{k: v for k, v in table.items()})
    except (ConfigError, TypeError, ValueError) as err:
        raise ConfigError(f"{label} [implementation]: {err}") from None


def study_mjcf_path(path: str, mjcf: str) -> str:
    """The MJCF file a study file at ``path`` names with ``mjcf`` (relative to the study file, or
    ``package:path/model.xml``)."""
    m = _PACKAGE_FILE.match(mjcf)
    folder = os.path.dirname(os.path.abspath(path))
    if m and not os.path.exists(os.path.join(folder, mjcf)):
        return package_file(m.group(1), m.group(2))
    return os.path.join(folder, mjcf)


def _stepping(label: str, simulation: Mapping) -> dict:
    if "dt" in simulation and not {"rtol", "atol"} & set(simulation):
        return dict(dt=float(simulation["dt"]), rtol=None, atol=None)
    if ("rtol" in simulation) != ("atol" in simulation):
        raise ConfigError(f"{label} [simulation]: give both rtol and atol, or dt alone")
    return dict(dt=simulation.get("dt"), rtol=float(simulation.get("rtol", 1e-6)),
                atol=float(simulation.get("atol", 1e-9)))


def _table(label: str, data: Mapping, key: str) -> Mapping:
    value = data.get(key, {})
    if not isinstance(value, Mapping):
        raise ConfigError(f"{label}: {key} must be a table ([{key}]), got {type(value).__name__}")
    return value


def _check_keys(label: str, table: Mapping, allowed: Sequence[str]) -> None:
    bad = sorted(set(table) - set(allowed))
    if bad:
        raise ConfigError(f"{label}: unknown key(s) {', '.join(bad)}; allowed: {', '.join(allowed)}")


def default_implementation(example: PaperExample) -> Implementation | None:
    """The digital implementation a system's own description asks for (a study file's
    ``[implementation]`` table), used by run, sweeps, tuning and the worst-case search whenever
    none is given; ``None``: the continuous loop."""
    return getattr(example, "implementation", None)


def resolved_examples() -> dict[str, PaperExample]:
    """The paper's examples and every example resolved so far, by name."""
    return {**PAPER_EXAMPLES, **_RESOLVED}


__all__ = ["CORNER_LIMIT", "DEFAULT_MASS_ERROR", "DEFAULT_MJCF_SPREAD", "DerivedGains", "EXAMPLE_ATTRIBUTES",
           "GAIN_SAMPLES", "GAMMA_MARGIN", "LAMBDA_MARGIN", "MATRIX_SMC_GAINS_SOURCE", "SystemExample",
           "TASK_KINDS", "check_example", "default_implementation", "example_from_module", "expand_patterns",
           "load_study", "make_example", "matrix_smc_design", "matrix_smc_gains", "mjcf_example", "package_file",
           "resolve_system", "resolved_examples", "spread_corners", "study_mjcf_path", "task_and_summary",
           "task_constraint"]
