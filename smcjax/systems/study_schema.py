"""The one validation layer of a study file (TOML): types, ranges and which keys exist, per table.

:func:`check_study` runs on the parsed file *before* the MJCF model is loaded or anything is compiled,
so a wrong value costs milliseconds, not a model load; every message names the file, the table and
the key (``study file arm.toml [simulation] t1: must be a finite number > 0, got 0``), never a
command-line option the user did not type.  What needs the model (a glob pattern that matches no
parameter, a joint name, the start configuration) is checked when the model is loaded, with the
same file/table/key prefix (:func:`smcjax.systems.loader.mjcf_example`'s ``label``).

The physical rules (:data:`PHYSICAL_RANGES`) hold for every parameter value a study file can give:
masses > 0 (the body's inertia is scaled with its mass, so inertias stay > 0), damping and armature
>= 0, gravity finite; relative spreads in [0, 1) (every corner of the box keeps the nominal sign).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from smcjax.closedloop.implementation import ANTI_WINDUP_MODES, VELOCITY_MODES
from smcjax.control.controllers import CONTROLLERS
from smcjax.errors import ConfigError
from smcjax.systems.mjcf import (
    ACTUATION_OPTIONS,
    CONTACT_OPTIONS,
    DYNAMICS_OPTIONS,
    FRICTIONLOSS_OPTIONS,
    LIMIT_OPTIONS,
)

#: the top-level keys and tables of a study file
STUDY_KEYS = (
    "name",
    "description",
    "system",
    "initial",
    "task",
    "nominal",
    "actual",
    "actual_factor",
    "spread",
    "controller",
    "simulation",
    "implementation",
)
#: the tables among :data:`STUDY_KEYS`
STUDY_TABLES = (
    "system",
    "initial",
    "task",
    "nominal",
    "actual",
    "actual_factor",
    "spread",
    "controller",
    "simulation",
    "implementation",
)
SYSTEM_KEYS = ("mjcf", "joints", "lock", "actuation", "contacts", "limits", "frictionloss", "keyframe", "dynamics")
SIMULATION_KEYS = ("t1", "dt", "rtol", "atol")
IMPLEMENTATION_KEYS = (
    "sample_period",
    "delay",
    "noise",
    "seed",
    "velocity",
    "quantization",
    "force_limit",
    "rate_limit",
    "anti_windup",
)
TASK_KEYS = (
    "point",
    "kind",
    "radius",
    "period",
    "plane",
    "center",
    "axes",
    "orientation",
    "alpha",
    "beta",
    "kinematics",
    "reference",
    "target",
    "joints",
    "amplitude",
    "phase",
    "times",
    "waypoints",
)
TASK_KINDS = ("circle", "hold", "function", "joints")
#: the parameter kinds by name prefix (mass:BODY, damping:JOINT, armature:JOINT, gravity) and what is allowed
PHYSICAL_RANGES: dict[str, tuple[Callable[[float], bool], str]] = {
    "mass": (lambda v: v > 0, "> 0 (kg; the body's inertia is scaled with its mass)"),
    "damping": (lambda v: v >= 0, ">= 0 (N·m·s/rad or N·s/m)"),
    "armature": (lambda v: v >= 0, ">= 0 (kg·m² or kg)"),
    "gravity": (lambda v: True, "a finite number (m/s², along the model's direction)"),
}
#: a relative spread (half-width, or std for dist=normal) keeps every draw's sign in [0, 1)
SPREAD_RANGE = "[0, 1) (a relative half-width: every corner nominal x (1 ± spread) keeps the nominal sign)"
_MODULE_SPEC = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*$")


def is_number(value) -> bool:
    """A TOML integer or float (not a boolean, not a string)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def parameter_kind(name: str) -> str | None:
    """``"mass:forearm"`` -> ``"mass"``; ``None`` for a pattern whose kind is open (``"*"``)."""
    head = name.split(":", 1)[0] if ":" in name else name
    return head if head in PHYSICAL_RANGES else None


class _Where:
    """``study file PATH [table]`` and the messages that name a key in it."""

    def __init__(self, path: str, table: str | None = None):
        self.path, self.table = path, table

    def __str__(self) -> str:
        return f"study file {self.path}" + (f" [{self.table}]" if self.table else "")

    def error(self, key: str | None, what: str) -> ConfigError:
        return ConfigError(f"{self}{f' {_key(key)}' if key is not None else ''}: {what}")


def _key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z_][\w-]*", key) else f'"{key}"'


def _got(value) -> str:
    return f"got {value!r}" + (
        "" if is_number(value) or isinstance(value, (list, dict)) else f" ({type(value).__name__})"
    )


def number(
    where: _Where, key: str, value, *, low: float | None = None, strict: bool = True, high: float | None = None
) -> float:
    """A finite number in the range (``low <`` or ``low <=``, ``< high``), else a ConfigError naming the key."""
    bound = "" if low is None else (f" > {low:g}" if strict else f" >= {low:g}")
    bound += "" if high is None else f" and < {high:g}"
    if not is_number(value) or not math.isfinite(value):
        raise where.error(key, f"must be a finite number{bound}, {_got(value)}")
    if (low is not None and (value <= low if strict else value < low)) or (high is not None and value >= high):
        raise where.error(key, f"must be a finite number{bound}, {_got(value)}")
    return float(value)


def numbers(
    where: _Where,
    key: str,
    value,
    *,
    low: float | None = None,
    strict: bool = True,
    scalar: bool = True,
    length: int | None = None,
) -> None:
    """A number (if ``scalar``) or a list of numbers, each as :func:`number`."""
    if scalar and is_number(value):
        number(where, key, value, low=low, strict=strict)
        return
    if not isinstance(value, list) or not value or (length is not None and len(value) != length):
        size = f"{length} numbers" if length is not None else "numbers"
        raise where.error(key, f"must be {'a number or ' if scalar else ''}a list of {size}, {_got(value)}")
    for i, v in enumerate(value):
        number(where, f"{key}[{i}]", v, low=low, strict=strict)


def choice(where: _Where, key: str, value, allowed: Sequence) -> None:
    if not isinstance(value, str) or value not in allowed:
        raise where.error(key, f"must be one of {', '.join(map(str, allowed))}, {_got(value)}")


def text(where: _Where, key: str, value, *, empty: bool = False) -> None:
    if not isinstance(value, str) or (not empty and not value.strip()):
        raise where.error(key, f"must be a {'' if empty else 'non-empty '}string, {_got(value)}")


def names(where: _Where, key: str, value) -> None:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise where.error(key, f"must be a list of names (strings), {_got(value)}")


def known_keys(where: _Where, table: Mapping, allowed: Sequence[str]) -> None:
    bad = sorted(set(table) - set(allowed))
    if bad:
        raise where.error(None, f"unknown key(s) {', '.join(map(_key, bad))}; allowed: {', '.join(allowed)}")


def table_of(where: _Where, data: Mapping, key: str) -> Mapping:
    value = data.get(key, {})
    if not isinstance(value, Mapping):
        raise where.error(key, f"must be a table ([{key}]), {_got(value)}")
    return value


def check_study(path: str, data: Mapping[str, Any]) -> None:
    """Refuse (:class:`ConfigError` naming file, table and key) a study file whose keys, types or ranges are
    wrong, before anything is loaded (module docstring)."""
    top = _Where(path)
    known_keys(top, data, STUDY_KEYS)
    for key in ("name", "description"):
        if key in data:
            text(top, key, data[key], empty=key == "description")
    tables = {key: table_of(top, data, key) for key in STUDY_TABLES}
    _system(_Where(path, "system"), tables["system"])
    initial = _Where(path, "initial")
    known_keys(initial, tables["initial"], ("q0", "qd0"))
    for key, value in tables["initial"].items():
        numbers(initial, key, value, scalar=False)
    _task(_Where(path, "task"), tables["task"])
    for table in ("nominal", "actual"):
        _parameters(_Where(path, table), tables[table])
    _factors(_Where(path, "actual_factor"), tables["actual_factor"])
    _spread(_Where(path, "spread"), tables["spread"])
    _controller(_Where(path, "controller"), tables["controller"])
    _simulation(_Where(path, "simulation"), tables["simulation"])
    _implementation(_Where(path, "implementation"), tables["implementation"])


def _system(where: _Where, table: Mapping) -> None:
    known_keys(where, table, SYSTEM_KEYS)
    if not isinstance(table.get("mjcf"), str) or not table["mjcf"].strip():
        raise ConfigError(
            f'{where} needs mjcf = "path/to/model.xml" (relative to the study file, or '
            f'"package:path/model.xml"); mjcf {_got(table.get("mjcf"))}'
        )
    for key, allowed in (
        ("actuation", ACTUATION_OPTIONS),
        ("contacts", CONTACT_OPTIONS),
        ("limits", LIMIT_OPTIONS),
        ("frictionloss", FRICTIONLOSS_OPTIONS),
        ("dynamics", DYNAMICS_OPTIONS),
    ):
        if key in table:
            choice(where, key, table[key], allowed)
    for key in ("joints", "lock"):
        if key in table:
            names(where, key, table[key])
    keyframe = table.get("keyframe")
    if keyframe is not None and not (
        isinstance(keyframe, str) or (is_number(keyframe) and int(keyframe) == keyframe and keyframe >= 0)
    ):
        raise where.error("keyframe", f"must be a keyframe name or an index >= 0, {_got(keyframe)}")


def _task(where: _Where, task: Mapping) -> None:
    known_keys(where, task, TASK_KEYS)
    if "kind" in task:
        choice(where, "kind", task["kind"], TASK_KINDS)
    for key in ("radius", "alpha", "beta"):
        if key in task:
            number(where, key, task[key], low=0.0)
    if "period" in task:
        numbers(where, "period", task["period"], low=0.0)
    for key in ("amplitude", "phase"):
        if key in task:
            numbers(where, key, task[key])
    for key in ("center", "target"):
        if key in task:
            numbers(where, key, task[key], scalar=False, length=3)
    if "times" in task:
        numbers(where, "times", task["times"], scalar=False)
    if "waypoints" in task:
        rows = task["waypoints"]
        if not isinstance(rows, list) or not rows:
            raise where.error("waypoints", f"must be a list of rows (one list of numbers per time), {_got(rows)}")
        for i, row in enumerate(rows):
            numbers(where, f"waypoints[{i}]", row, scalar=False)
    for key in ("point", "orientation"):
        if key in task:
            text(where, key, task[key])
    if "kinematics" in task:
        choice(where, "kinematics", task["kinematics"], ("chain", "mjx"))
    if "reference" in task and (not isinstance(task["reference"], str) or not _MODULE_SPEC.match(task["reference"])):
        raise where.error("reference", f'must be "package.module:function", {_got(task["reference"])}')
    if "joints" in task:
        names(where, "joints", task["joints"])
    if "axes" in task and not isinstance(task["axes"], (str, list)):
        raise where.error("axes", f'must be a string such as "xz" or a list of axis vectors, {_got(task["axes"])}')


def _parameters(where: _Where, table: Mapping) -> None:
    """[nominal] / [actual]: parameter (or glob pattern) -> value, within :data:`PHYSICAL_RANGES`."""
    for key, value in table.items():
        kind = parameter_kind(key)
        ok, allowed = PHYSICAL_RANGES.get(kind, (lambda v: True, "a finite number"))
        number(where, key, value)
        if not ok(value):
            raise where.error(key, f"must be {allowed}, got {value!r}")


def _factors(where: _Where, table: Mapping) -> None:
    """[actual_factor]: multiples of the nominal values (a mass factor > 0, the others >= 0)."""
    for key, value in table.items():
        kind = parameter_kind(key)
        number(where, key, value, low=0.0, strict=kind in ("mass", None))


def _spread(where: _Where, table: Mapping) -> None:
    for key, value in table.items():
        if not is_number(value) or not math.isfinite(value) or not 0 <= value < 1:
            raise where.error(key, f"must lie in {SPREAD_RANGE}, {_got(value)}")


def _controller(where: _Where, table: Mapping) -> None:
    known_keys(where, table, ("default", "gains"))
    if "default" in table:
        choice(where, "default", table["default"], tuple(CONTROLLERS))
    gains = table.get("gains", {})
    if not isinstance(gains, Mapping):
        raise where.error("gains", f"must be tables [controller.gains.NAME], {_got(gains)}")
    for name, values in gains.items():
        sub = _Where(where.path, f"controller.gains.{name}")
        if name not in CONTROLLERS:
            raise sub.error(None, f"unknown controller {name!r}; one of {', '.join(CONTROLLERS)}")
        if not isinstance(values, Mapping):
            raise sub.error(None, f"must be a table of gains (b = 10.0, ...), {_got(values)}")
        for key, value in values.items():
            numbers(sub, key, value)


def _simulation(where: _Where, table: Mapping) -> None:
    known_keys(where, table, SIMULATION_KEYS)
    for key in SIMULATION_KEYS:
        if key in table:
            number(where, key, table[key], low=0.0)
    if ("rtol" in table) != ("atol" in table):
        raise where.error(None, "give both rtol and atol (adaptive steps), or dt alone (a fixed step)")


def _implementation(where: _Where, table: Mapping) -> None:
    if not table:
        return
    known_keys(where, table, IMPLEMENTATION_KEYS)
    if "sample_period" not in table:
        raise where.error("sample_period", "is needed (s); the other keys refine it")
    number(where, "sample_period", table["sample_period"], low=0.0)
    for key in ("delay",):
        if key in table:
            number(where, key, table[key], low=0.0, strict=False)
    if "quantization" in table:
        number(where, "quantization", table["quantization"], low=0.0)
    for key in ("force_limit", "rate_limit"):
        if key in table:
            numbers(where, key, table[key], low=0.0)
    seed = table.get("seed")
    if seed is not None and not (is_number(seed) and math.isfinite(seed) and int(seed) == seed and seed >= 0):
        raise where.error("seed", f"must be an integer >= 0, {_got(table['seed'])}")
    if "velocity" in table:
        choice(where, "velocity", table["velocity"], VELOCITY_MODES)
    if "anti_windup" in table:
        choice(where, "anti_windup", table["anti_windup"], ANTI_WINDUP_MODES)
    noise = table.get("noise")
    if noise is not None:
        if not isinstance(noise, Mapping):
            raise where.error("noise", f"must be a table like {{q = 1e-5, qd = 1e-3}}, {_got(noise)}")
        for key, value in noise.items():
            numbers(where, f"noise.{key}", value, low=0.0, strict=False)


def check_physical(label: str, table: str, values: Mapping[str, float]) -> None:
    """Every value of ``values`` (parameter -> number, after pattern expansion) within :data:`PHYSICAL_RANGES`."""
    for key, value in values.items():
        ok, allowed = PHYSICAL_RANGES.get(parameter_kind(key), (lambda v: True, "a finite number"))
        if not (math.isfinite(value) and ok(value)):
            raise ConfigError(f"{label} [{table}] {_key(key)}: must be {allowed}, got {value!r}")


def check_corners(label: str, nominal: Mapping[str, float], spread: Mapping[str, float]) -> None:
    """The spread's box nominal x (1 ± spread): each fraction in [0, 1) and both ends of every parameter
    physical (so every corner is: M stays positive definite over the box)."""
    for key, f in spread.items():
        if not (math.isfinite(f) and 0 <= f < 1):
            raise ConfigError(f"{label} [spread] {_key(key)}: must lie in {SPREAD_RANGE}, got {f!r}")
        ok, allowed = PHYSICAL_RANGES.get(parameter_kind(key), (lambda v: True, "a finite number"))
        for end, value in (("lower", nominal[key] * (1 - f)), ("upper", nominal[key] * (1 + f))):
            if not ok(value):
                raise ConfigError(
                    f"{label} [spread] {_key(key)} = {f:g}: the box's {end} end {key} = {value:g} "
                    f"(nominal {nominal[key]:g}) is not {allowed}"
                )


__all__ = [
    "IMPLEMENTATION_KEYS",
    "PHYSICAL_RANGES",
    "SIMULATION_KEYS",
    "SPREAD_RANGE",
    "STUDY_KEYS",
    "STUDY_TABLES",
    "SYSTEM_KEYS",
    "TASK_KEYS",
    "TASK_KINDS",
    "check_corners",
    "check_physical",
    "check_study",
    "is_number",
    "parameter_kind",
]
