"""``smcjax tune SYSTEM [--controller NAME] [--draws N] [--steps K] [--loss TERM[=W] ...] ...``."""

from __future__ import annotations

import math
from collections.abc import Sequence

from smcjax.cli.implementation_options import implementation_from_args
from smcjax.cli.options import as_option_names, check_output_dir, parse_key_values
from smcjax.closedloop.settings import SolverSettings
from smcjax.errors import ConfigError
from smcjax.plots.tuning import save_tuning_figures
from smcjax.studies.tune import GRADIENT_ENGINES, LOSS_TERMS, LossSpec
from smcjax.studies.tune import training_settings as library_training_settings
from smcjax.studies.tune.evaluation import heldout_settings, tune_and_evaluate
from smcjax.studies.uncertainty import check_spread
from smcjax.systems import resolve_system


def parse_loss_option(items: Sequence[str] | None) -> dict[str, float]:
    """``["ise", "effort=0.1"]`` -> ``{"ise": 1.0, "effort": 0.1}`` (a bare name has weight 1)."""
    out: dict[str, float] = {}
    for item in items or []:
        for part in item.split(","):
            key, sep, val = part.strip().partition("=")
            if key not in LOSS_TERMS:
                raise ConfigError(f"--loss: unknown term {key!r}; choose from {', '.join(LOSS_TERMS)}")
            if key in out:  # the repeated-key rule of --gain/--actual/--spread
                raise ConfigError(f"--loss {key} is given twice ({key}={out[key]:g} and {part.strip()!r}); "
                                  "give it once")
            try:
                weight = float(val) if sep else 1.0
            except ValueError:
                raise ConfigError(f"--loss {key}: {val!r} is not a number") from None
            if not (math.isfinite(weight) and weight >= 0):
                raise ConfigError(f"--loss {key}: the weight must be a finite number >= 0, got {val.strip()!r}")
            out[key] = weight
    return out or {"ise": 1.0}


def _number_or_none(value, option: str) -> float | None:
    """``'none'`` -> ``None``, else the number (a :class:`ConfigError` naming ``option`` otherwise)."""
    if value is None or str(value).strip().lower() == "none":
        return None
    try:
        return float(value)
    except ValueError:
        raise ConfigError(f"{option}: {value!r} is neither a number nor 'none'") from None


def training_settings(args, example) -> SolverSettings:
    """The training set-up from ``--t1/--dt/--rtol/--atol/--solver``, the rest from the library's
    :func:`~smcjax.studies.tune.training_settings` (the system's training defaults, shared with
    ``tune()`` from Python).  ``--actual`` (the actual parameters are drawn) is refused; errors
    name the option."""
    if args.actual:
        raise ConfigError("tune: --actual is not used (actual parameters are drawn); "
                          "see --draws/--seed and --spread")
    try:
        return library_training_settings(example, t1=args.t1, dt=args.dt, rtol=args.rtol, atol=args.atol,
                                         solver=args.solver)
    except ConfigError as err:
        raise ConfigError(f"tune: {as_option_names(str(err))}") from None


def engine_options(args) -> dict:
    """``--method/--gradients/--inner-corners`` as :func:`~smcjax.studies.tune.tune` keywords
    (``--checkpoints`` checked too)."""
    method = str(args.method).strip().lower()
    if method not in GRADIENT_ENGINES:
        raise ConfigError(f"--method: {args.method!r} is not one of {', '.join(GRADIENT_ENGINES)}")
    if args.checkpoints is not None and args.checkpoints < 1:
        raise ConfigError(f"--checkpoints must be an integer >= 1, got {args.checkpoints}")
    corners = str(args.inner_corners).strip().lower()
    if corners not in ("auto", "none"):
        raise ConfigError(f"--inner-corners: {args.inner_corners!r} is not one of auto, none")
    return {"method": method, "gradients": args.gradients, "inner_corners": "auto" if corners == "auto" else False}


def _heldout_sim(args, example) -> dict | None:
    """``--heldout-t1`` as ``heldout_sim`` of :func:`tune_and_evaluate`, checked before training."""
    if args.heldout_t1 is None:
        return None
    try:
        heldout_settings(example, t1=args.heldout_t1)
    except ConfigError as err:
        raise ConfigError(f"tune: --heldout-t1: {err}") from None
    return dict(t1=args.heldout_t1)


def robust_options(args) -> dict:
    """``--robust/--inner-steps/--inner-starts`` as :func:`tune` keywords (errors name the option)."""
    mode = str(args.robust).strip().lower()
    if mode not in ("none", "worst-case"):
        raise ConfigError(f"--robust: {args.robust!r} is not one of none, worst-case")
    out: dict = {"robust": None if mode == "none" else mode}
    for option, value, key in (("--inner-steps", args.inner_steps, "inner_steps"),
                               ("--inner-starts", args.inner_starts, "inner_starts")):
        try:
            n = int(str(value))
        except ValueError:
            n = 0
        if n < 1:
            raise ConfigError(f"{option} must be an integer >= 1, got {value!r}")
        out[key] = n
    return out


def _loss_spec(args) -> LossSpec:
    return LossSpec(weights=parse_loss_option(args.loss), reduce=args.reduce, alpha=args.cvar_alpha,
                    effort_limit=_number_or_none(args.effort_limit, "--effort-limit"))


def _names(text: str | None, option: str = "--tune") -> tuple[str, ...]:
    """``"b,k"`` -> ``("b", "k")``; a name given twice (``b,b``) or an empty list is refused, naming ``option``."""
    names = tuple(s.strip() for s in (text or "").split(",") if s.strip())
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"{option}: {', '.join(twice)} given twice in {text!r}; give each gain once")
    if text is not None and option == "--tune" and not names:
        raise ConfigError(f"{option}: give at least one gain name (e.g. b,k,eps), got {text!r}")
    return names


def check_counts(args) -> None:
    """The counts and sizes of ``smcjax tune``, checked (and named) before the system is loaded; never clipped."""
    for option, value, low in (("--draws", args.draws, 1), ("--steps", args.steps, 0),
                               ("--heldout-draws", args.heldout_draws, 1)):
        if value < low:
            raise ConfigError(f"{option} must be an integer >= {low}, got {value}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise ConfigError(f"--lr must be a finite number > 0, got {args.lr}")
    if not (math.isfinite(args.cvar_alpha) and 0 <= args.cvar_alpha < 1):
        raise ConfigError(f"--cvar-alpha must lie in [0, 1), got {args.cvar_alpha}")
    if args.heldout_t1 is not None and not (math.isfinite(args.heldout_t1) and args.heldout_t1 > 0):
        raise ConfigError(f"--heldout-t1 must be a finite number > 0, got {args.heldout_t1}")


def tune_command(args) -> int:
    """``smcjax tune``: tune on training draws, judge on held-out draws, write ``--out``."""
    check_counts(args)
    tuned = None if args.tune is None else _names(args.tune)
    per_coordinate = _names(args.per_coordinate, "--per-coordinate")
    loss = _loss_spec(args)
    initial_gains = parse_key_values(args.gain, "--gain")
    spread = parse_key_values(args.spread, "--spread") or None
    ex = resolve_system(args.system)
    name = args.controller or ex.default_controller
    training = training_settings(args, ex)
    cap = "auto" if args.max_s_gain is None else _number_or_none(args.max_s_gain, "--max-s-gain")
    if spread is not None:
        try:
            check_spread(ex, spread)
        except ConfigError as err:
            raise ConfigError(f"tune: {err}") from None
    robust = robust_options(args)
    engine = engine_options(args)
    out = args.out or f"tune-{ex.name}-{name}"
    check_output_dir(out, "--out")
    rep = tune_and_evaluate(
        ex, name, out=out, draws=args.draws, heldout_draws=args.heldout_draws,
        seed=args.seed, heldout_seed=args.heldout_seed, heldout_sim=_heldout_sim(args, ex),
        steps=args.steps, optimizer=args.optimizer, lr=args.lr, loss=loss,
        tuned=tuned, initial_gains=initial_gains, max_s_gain=cap, t1=training.t1,
        dt=training.dt, rtol=training.rtol, atol=training.atol, checkpoints=args.checkpoints,
        per_coordinate=per_coordinate, solver=training.solver, figures=save_tuning_figures, spread=spread,
        implementation=implementation_from_args(args), overlap=not args.no_overlap,
        **robust, **engine)
    tr = rep["training"]
    print(f"{tr['seconds_per_step']:.2f} s per optimisation step (compile {tr['compile_seconds']:.1f} s), "
          f"peak RSS {tr['peak_rss_mb']:.0f} MB; engine: {tr['engine']['reason']}")
    print("tuned gains:", rep["gains"])
    wc = rep["heldout"].get("worst_case")
    if wc:
        print(f"fresh worst case max_t ||e||_inf: initial {wc['initial']['value']:.6g}, "
              f"tuned {wc['tuned']['value']:.6g} {rep['unit']}")
    if rep["run_command"]:
        print(rep["run_command"])
    for f in rep["files"]:
        print(f"wrote {f}")
    return 0
