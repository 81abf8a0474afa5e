"""Options shared by the subcommands and the rules that turn them into plain settings.

The step/tolerance/solver rules live in :class:`smcjax.closedloop.settings.SolverSettings`; this
module only reads them off the command line (:func:`resolve_run_settings`), parses ``KEY=VALUE``
options (:func:`parse_key_values`), checks output paths before any compute
(:func:`check_output_file`, :func:`check_output_dir`) and runs the step-stability guard.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import sys
import tempfile
from collections.abc import Sequence

import numpy as np

from smcjax.batch.adaptive import EXPLICIT
from smcjax.batch.engine import Adaptive, select_engine
from smcjax.cli.parsers import add_problem_options as add_problem_options
from smcjax.closedloop.settings import SOLVERS as SOLVERS
from smcjax.closedloop.settings import SolverSettings
from smcjax.closedloop.settings import make_solver as make_solver
from smcjax.closedloop.simulate import ADAPTIVE_MAX_STEPS
from smcjax.closedloop.stability import StabilityReport, check_step
from smcjax.control.controllers import make_controller
from smcjax.errors import ConfigError
from smcjax.studies.uncertainty import UncertaintySet, default_spread, split_spread
from smcjax.systems import resolve_system


def parse_key_values(pairs: Sequence[str] | None, option: str) -> dict[str, float]:
    """``["b=10", "eps=1e-3"]`` -> ``{"b": 10.0, "eps": 0.001}``.

    A :class:`ConfigError` naming ``option`` for a missing ``=``, a value that is not a finite
    number (``nan``, ``inf``) or a key given twice (``--gain b=20 --gain b=30``).
    """
    out: dict[str, float] = {}
    for item in pairs or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"{option} expects KEY=VALUE, got {item!r}")
        if key in out:
            raise ConfigError(f"{option} {key} is given twice ({key}={out[key]:g} and {item!r}); give it once")
        try:
            number = float(value)
        except ValueError:
            raise ConfigError(f"{option} {key}: {value!r} is not a number") from None
        if not math.isfinite(number):
            raise ConfigError(f"{option} {key}: must be a finite number, got {value.strip()!r}")
        out[key] = number
    return out


def parse_spread(pairs: Sequence[str] | None, option: str = "--spread") -> dict:
    """``--spread`` values: ``NAME=FRACTION`` (a float), or ``NAME=LO:HI`` (an absolute interval, a
    ``(lo, hi)`` pair) for the implementation parameters (``delay=0:2e-3``, ``force_limit=20:40``,
    ``noise:q=0:1e-4``; :data:`~smcjax.closedloop.implementation.DRAWN_PARAMETERS`).  A name may
    contain ``:`` (``mass:link1``, ``noise:q``): the value is what follows the ``=``."""
    plain, out = [], {}
    for item in pairs or []:
        key, sep, value = item.partition("=")
        if sep and ":" in value:
            key = key.strip()
            if key in out or any(p.partition("=")[0].strip() == key for p in plain):
                raise ConfigError(f"{option} {key} is given twice; give it once")
            lo, _, hi = value.partition(":")
            try:
                pair = (float(lo), float(hi))
            except ValueError:
                raise ConfigError(f"{option} {key}: {value!r} is not an interval LO:HI of two numbers") from None
            if not all(math.isfinite(v) for v in pair):
                raise ConfigError(f"{option} {key}: the interval must be finite, got {value.strip()!r}")
            out[key] = pair
        else:
            plain.append(item)
    return {**parse_key_values(plain, option), **out}


def check_output_file(path: str | None, option: str) -> None:
    """Refuse, before any compute, an output file that cannot be written: by trying.

    ``path`` must not be a folder; an existing file is opened for appending (its content is not
    changed), a new one is created (with any missing folders in between) and removed again.  Asking
    ``os.access`` is not enough: it says yes to root everywhere, and to paths under ``/proc``.
    """
    if path is None:
        return
    if os.path.isdir(path):
        raise ConfigError(f"{option} {path}: is a folder; give a file name such as {os.path.join(path, 'out.json')}")
    if os.path.exists(path):
        try:
            with open(path, "ab"):
                pass
        except OSError as err:
            raise ConfigError(f"{option} {path}: the file exists and cannot be written ({err.strerror})") from None
        return
    folder = os.path.dirname(os.path.abspath(path))
    made = _make_folders(folder, path, option)
    try:
        with open(path, "xb"):
            pass
        os.remove(path)
    except OSError as err:
        raise ConfigError(f"{option} {path}: cannot create the file ({err.strerror})") from None
    finally:
        _remove_folders(made)


def check_output_dir(path: str | None, option: str) -> None:
    """Refuse, before any compute, an output folder that is an existing file or cannot be written: a
    probe file is created in it (the folder too, if missing) and removed again."""
    if path is None:
        return
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"{option} {path}: is an existing file, not a folder")
    made = _make_folders(os.path.abspath(path), path, option)
    try:
        fd, probe = tempfile.mkstemp(prefix=".smcjax-write-probe-", dir=path)
        os.close(fd)
        os.remove(probe)
    except OSError as err:
        raise ConfigError(f"{option} {path}: cannot write into the folder ({err.strerror})") from None
    finally:
        _remove_folders(made)


def _make_folders(folder: str, path: str, option: str) -> list[str]:
    """Create ``folder`` and its missing parents; the ones created, deepest first (to remove again)."""
    missing, at = [], folder
    while not os.path.exists(at):
        missing.append(at)
        at = os.path.dirname(at)
    if not os.path.isdir(at):
        raise ConfigError(f"{option} {path}: {at} is a file, not a folder")
    made = []
    try:
        for f in reversed(missing):
            os.mkdir(f)
            made.insert(0, f)
    except OSError as err:
        _remove_folders(made)
        raise ConfigError(f"{option} {path}: cannot create the folder {f} ({err.strerror})") from None
    return made


def _remove_folders(made: list[str]) -> None:
    for f in made:
        with contextlib.suppress(OSError):
            os.rmdir(f)


#: SolverSettings field -> the command-line option that sets it
_OPTION_OF = {"t1": "--t1", "dt": "--dt", "rtol": "--rtol", "atol": "--atol", "max_steps": "--max-steps"}


def as_option_names(message: str) -> str:
    """A :class:`SolverSettings` message with its field names as options (``dt`` -> ``--dt``)."""
    return re.sub(r"(?<![\w-])(t1|dt|rtol|atol|max_steps)\b", lambda m: _OPTION_OF[m.group(1)], message)


def resolve_run_settings(args) -> dict:
    """Turn parsed options into plain settings, validated before any compute.

    Returns ``example``, ``problem``, ``controller_name``, ``controller``, ``gains``, ``actual``,
    ``settings`` (the one :class:`SolverSettings`) and ``sim`` (= ``settings.simulate_kwargs()``,
    for callers not yet converted); ``stability_forced`` when ``--force`` overrode the guard.
    """
    ex = resolve_system(args.system)
    name = getattr(args, "controller", None) or ex.default_controller
    gains = {**ex.gains.get(name, {}), **parse_key_values(getattr(args, "gain", []), "--gain")}
    actual = parse_key_values(args.actual, "--actual")
    try:
        make_solver(args.solver)
    except ConfigError as err:
        raise ConfigError(f"--solver: {err}") from None
    try:
        settings = SolverSettings.resolve(ex, t1=args.t1, dt=args.dt, rtol=args.rtol, atol=args.atol,
                                          solver=args.solver, max_steps=getattr(args, "max_steps", None))
    except ConfigError as err:
        message = as_option_names(str(err))
        raise ConfigError("--" + message if message.startswith("solver ") else message) from None
    try:
        problem = ex.problem(actual=actual)
    except ConfigError as err:
        raise ConfigError(f"--actual: {err}") from None
    try:
        controller = make_controller(name, gains)
        controller.check_dimension(problem.n)
    except ConfigError as err:
        raise ConfigError(f"--gain: {err}") from None
    out = dict(example=ex, problem=problem, controller_name=name, controller=controller,
               gains=gains, actual={**ex.actual_params, **actual}, settings=settings,
               sim=settings.simulate_kwargs())
    if getattr(args, "sample_period", None) is None:  # the sampled loop's held force makes neither apply
        check_run_length(args, out)  # refuses (exit 2) > 1e9 fixed steps unless --force; announces long runs
        stability_guard(args, out)  # refuses (ConfigError, exit 2) an unstable fixed step unless --force
    return out


#: fixed-step runs of more steps than this are refused unless ``--force`` (1e9 steps ≈ hours)
MAX_STEPS_WITHOUT_FORCE: int = 10**9
#: fixed-step runs of at least this many steps print their step count and estimated time first
ANNOUNCE_STEPS: int = 10**6
#: closed-loop right-hand-side evaluations per step (implicit solvers: a rough count with Newton iterations)
EVALS_PER_STEP: dict[str, int] = {"euler": 1, "heun": 2, "bosh3": 3, "tsit5": 6, "dopri5": 6, "dopri8": 12,
                                  "kvaerno3": 15, "kvaerno5": 30}
#: µs per right-hand-side evaluation, measured with compiled ``simulate`` (Dopri5: spherical 24 µs/step,
#: triple 55 µs/step) on a shared 2-core CPU at load ≈ 8, so an upper estimate for most machines
US_PER_EVAL: dict[str, float] = {"spherical-pendulum": 4.0, "triple-pendulum": 9.0}


def estimated_run_time(system: str, settings: SolverSettings) -> float | None:
    """A rough run time (s, compile excluded) of a fixed-step run: steps × evaluations × µs; ``None`` if adaptive."""
    steps = settings.fixed_steps
    if steps is None:
        return None
    return steps * EVALS_PER_STEP.get(settings.solver, 12) * US_PER_EVAL.get(system, 10.0) * 1e-6


def _duration(seconds: float) -> str:
    for unit, size in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= size:
            return f"{seconds / size:.3g} {unit}"
    return f"{seconds:.2g} s"


def _adaptive_steps(settings: dict) -> tuple[float, float] | None:
    """(at least how many steps, the stable step h) of an adaptive *explicit* run, else ``None``.

    An explicit solver cannot step beyond its stability limit h_max = |real-axis limit| / |λ| for
    the closed loop's fastest rate λ (at q₀, :func:`~smcjax.closedloop.stability.check_step`), so
    it needs at least about t₁ / h_max steps (triple pendulum, paper gains, 10 s: h_max = 6.2e-5 s at
    q₀, 1.6e5 estimated, 4.0e5 taken at rtol 1e-8).  ``None`` for implicit solvers and controllers
    without a linear rate (sign SMC, u = 0).
    """
    solver_settings: SolverSettings = settings["settings"]
    report = _checked_step(settings["problem"], settings["controller"], None, solver_settings.diffrax_solver())
    h = None if report is None else report.max_stable_dt
    if h is None:
        return None
    return (solver_settings.t1 / h if h > 0 else math.inf), h


def check_run_length(args, settings: dict) -> float | None:
    """Refuse an absurdly long run before it starts; announce a long one.  Returns the step count.

    * fixed step: more than :data:`MAX_STEPS_WITHOUT_FORCE` steps (``--t1``/``--dt``) is a
      :class:`ConfigError` unless ``--force``;
    * adaptive explicit: when the stability limit alone (:func:`_adaptive_steps`) needs more than
      twice the step cap (``--max-steps``, default 1e7), the run could only end in
      ``max_steps_reached`` after minutes: a :class:`ConfigError` unless ``--force``;
    * from :data:`ANNOUNCE_STEPS` steps on, the step count and an estimate of the run time
      (:func:`estimated_run_time`) are printed to stderr first.
    """
    solver_settings: SolverSettings = settings["settings"]
    force = getattr(args, "force", False)
    if solver_settings.adaptive and getattr(args, "draws", None) is not None:
        engine, _ = select_engine(solver_settings, settings["problem"], settings["controller"],
                                  method=getattr(args, "method", None) or "auto")
        if isinstance(engine, Adaptive) and engine.method not in EXPLICIT:
            return None  # the sweep's engine is a Rosenbrock method (L-stable): no explicit-step bound
    if solver_settings.adaptive:
        est = _adaptive_steps(settings)
        if est is None:
            return None
        steps, h = est
        cap = solver_settings.max_steps or ADAPTIVE_MAX_STEPS
        what = (f"the closed loop's fastest rate limits {solver_settings.solver}'s stable step to {h:.3g} s, so "
                f"--t1 {solver_settings.t1:g} needs at least {steps:.3g} adaptive steps")
        if steps > 2 * cap:
            if not force:
                raise ConfigError(f"{what}, more than the cap --max-steps {cap:.3g}: the run cannot finish. Use "
                                  "an implicit solver (--solver kvaerno5), a shorter --t1 or gentler --gain values, "
                                  "or pass --force to run anyway")
            print(f"warning: {what}, more than the cap --max-steps {cap:.3g} (--force: running anyway)",
                  file=sys.stderr)
        elif steps >= ANNOUNCE_STEPS:
            seconds = steps * EVALS_PER_STEP.get(solver_settings.solver, 12) * US_PER_EVAL.get(
                settings["example"].name, 10.0) * 1e-6
            print(f"note: {what} (estimated {_duration(seconds)}, compile excluded)", file=sys.stderr)
        return steps
    steps = solver_settings.fixed_steps
    est = estimated_run_time(settings["example"].name, solver_settings)
    what = (f"--t1 {solver_settings.t1:g} / --dt {solver_settings.dt:g} = {steps:,} fixed steps "
            f"(estimated {_duration(est)} per run with {solver_settings.solver}, compile excluded)")
    if steps > MAX_STEPS_WITHOUT_FORCE:
        if not force:
            raise ConfigError(f"{what}: more than {MAX_STEPS_WITHOUT_FORCE:.0e} steps; give a shorter --t1 or "
                              "a larger --dt (or --rtol/--atol for adaptive steps), or pass --force to run anyway")
        print(f"warning: {what} (--force: running anyway)", file=sys.stderr)
    elif steps >= ANNOUNCE_STEPS:
        print(f"note: {what}", file=sys.stderr)
    return steps


def _checked_step(problem, controller, dt, solver, **kw) -> StabilityReport | None:
    """:func:`check_step`, or ``None`` where the linearisation is not finite (e.g. masses of 1e-282 kg).

    Huge gains overflow the stability polynomial; that is reported in the result, not warned about.
    """
    with np.errstate(all="ignore"):
        return check_step(problem, controller, dt, solver, **kw)


def stability_guard(args, settings: dict) -> StabilityReport | None:
    """``smcjax run``/``sweep``: refuse (:class:`ConfigError`, exit status 2) an unstable fixed step.

    For ``sweep`` (``args.draws``) the worst case is taken over the uncertainty box of the draws
    (``--spread``/``--dist``/``--actual``); ``--force`` turns the refusal into a warning.
    """
    solver_settings: SolverSettings = settings["settings"]
    if solver_settings.adaptive:
        return None
    ex, controller = settings["example"], settings["controller"]
    bounds = None
    # angle coordinates: M_a(q) changes along the motion, so take the worst case over the torus
    configurations = "angles" if getattr(ex, "unit", None) == "rad" else None
    if getattr(args, "draws", None) is not None:
        spread = parse_spread(getattr(args, "spread", [])) or default_spread(ex)
        spread = split_spread(spread)[0]  # the actual system's part (implementation parameters: the sampled loop)
        center = {**ex.nominal_params, **parse_key_values(args.actual, "--actual")}
        uset = UncertaintySet(ex.actual_keys, center, spread, getattr(args, "dist", "uniform"))
        bounds = uset.bounds()
        problem = ex.problem(actual=center)
    else:
        problem = settings["problem"]
    report = _checked_step(problem, controller, solver_settings.dt, solver_settings.diffrax_solver(),
                           bounds=bounds, configurations=configurations)
    if report is None or (report.stable is None and "not finite" in (report.note or "")):
        what = ("the step-stability guard cannot assess --dt: the closed loop's linearisation at q0 is not "
                "finite for these --gain/--actual values (NaN or overflow)")
        if not getattr(args, "force", False):
            raise ConfigError(f"{what}; give moderate --gain/--actual values, or pass --force to run anyway")
        print(f"warning: {what} (--force: running anyway)", file=sys.stderr)
        settings["stability_forced"] = True
        return report
    if report.stable is False:
        if getattr(args, "force", False):
            print(f"warning: {report.message()} (--force: running anyway)", file=sys.stderr)
            settings["stability_forced"] = True
        else:
            raise ConfigError(f"--dt {solver_settings.dt:g}: {report.message()} Pass --force to run anyway.")
    return report


__all__ = ["SOLVERS", "add_problem_options", "as_option_names", "check_output_dir", "check_output_file",
           "check_run_length", "estimated_run_time", "make_solver",
           "parse_key_values", "parse_spread", "resolve_run_settings", "stability_guard"]
