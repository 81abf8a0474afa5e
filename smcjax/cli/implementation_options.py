"""The CLI options of a digital implementation (issue 21), for any subcommand that simulates.

``add_implementation_options(parser)`` adds ``--sample-period``, ``--delay``, ``--noise KEY=SIGMA``,
``--velocity``, ``--quantization``, ``--force-limit``, ``--rate-limit``, ``--anti-windup`` and
``--noise-seed``; ``implementation_from_args(args)`` turns them into one validated
:class:`~smcjax.closedloop.implementation.Implementation` (``None`` without ``--sample-period``:
the continuous loop).  An implementation option without ``--sample-period`` is an error.
"""

from __future__ import annotations

import argparse
import math

from smcjax.closedloop.implementation import ANTI_WINDUP_MODES, VELOCITY_MODES, Implementation
from smcjax.errors import ConfigError

#: the ``args`` attributes of the options, with their defaults (None = not given)
_OPTIONS = {"sample_period": None, "delay": None, "noise": [], "velocity": None, "quantization": None,
            "force_limit": None, "rate_limit": None, "anti_windup": None, "noise_seed": None}
#: the sub-step of the sampled loop when neither --dt nor the system's set-up gives a fixed step
DEFAULT_SUB_STEP = 1e-4


def add_implementation_options(p: argparse.ArgumentParser) -> None:
    """Add the digital-implementation options to ``p`` (one argument group)."""
    g = p.add_argument_group("digital implementation (sampled-data control, issue 21)")
    g.add_argument("--sample-period", type=float, default=None, metavar="TS",
                   help="sample the controller every TS s with a zero-order hold (default: continuous); "
                        "--dt is then the largest integration sub-step inside a period")
    g.add_argument("--delay", type=float, default=None, metavar="TAU",
                   help="computation delay in s: F_k acts from t_k + TAU (default 0; one sample = TS)")
    g.add_argument("--noise", action="append", default=[], metavar="KEY=SIGMA",
                   help="Gaussian measurement noise σ on the sampled actual state: KEY q, qd, q[i] or qd[i] "
                        "(coordinate units); repeatable")
    g.add_argument("--noise-seed", type=int, default=None, metavar="SEED",
                   help="seed of the measurement noise (default 0); with the draw and sample index it keys "
                        "a counter-based PRNG")
    g.add_argument("--velocity", choices=VELOCITY_MODES, default=None,
                   help="measured q̇_c (default) or the backward difference of the measured positions")
    g.add_argument("--quantization", type=float, default=None, metavar="DELTA",
                   help="round the measured positions to multiples of DELTA (encoder resolution)")
    g.add_argument("--force-limit", default=None, metavar="F[,F,...]",
                   help="clip each coordinate of the force F_k to ±F (one value, or one per coordinate)")
    g.add_argument("--rate-limit", default=None, metavar="R[,R,...]",
                   help="bound |F_k - F_{k-1}| by R·TS (force units per s; one value or one per coordinate)")
    g.add_argument("--anti-windup", choices=ANTI_WINDUP_MODES, default=None,
                   help="conditional: freeze the integral of a saturated coordinate while the error pushes "
                        "further into saturation (default none)")


def _numbers(text: str | None, option: str):
    if text is None:
        return None
    try:
        vals = [float(x) for x in str(text).split(",")]
    except ValueError:
        raise ConfigError(f"{option}: expected a number or comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"{option}: must be finite, got {text!r}")
    return vals[0] if len(vals) == 1 else vals


def _noise(items) -> dict | None:
    out: dict[str, float] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--noise expects KEY=SIGMA (KEY q, qd, q[i], qd[i]), got {item!r}")
        if key in out:
            raise ConfigError(f"--noise {key} is given twice; give it once")
        try:
            out[key] = float(value)
        except ValueError:
            raise ConfigError(f"--noise {key}: {value!r} is not a number") from None
    return out or None


def implementation_from_args(args) -> Implementation | None:
    """The :class:`Implementation` the options describe, or ``None`` (continuous loop).

    Errors name the option (``--delay: ...``)."""
    vals = {k: getattr(args, k, d) for k, d in _OPTIONS.items()}
    if vals["sample_period"] is None:
        given = [k for k, d in _OPTIONS.items() if vals[k] not in (None, [], d)]
        if given:
            names = ", ".join("--" + k.replace("_", "-") for k in given)
            raise ConfigError(f"{names} {'needs' if len(given) == 1 else 'need'} --sample-period (the digital implementation is off without it)")
        return None
    kw = dict(sample_period=vals["sample_period"],
              delay=0.0 if vals["delay"] is None else vals["delay"],
              noise=_noise(vals["noise"]),
              seed=0 if vals["noise_seed"] is None else vals["noise_seed"],
              velocity=vals["velocity"] or "measured",
              quantization=vals["quantization"],
              force_limit=_numbers(vals["force_limit"], "--force-limit"),
              rate_limit=_numbers(vals["rate_limit"], "--rate-limit"),
              anti_windup=vals["anti_windup"] or "none")
    try:
        return Implementation(**kw)
    except ConfigError as err:
        text = str(err).replace("Implementation: ", "")
        for k in _OPTIONS:
            text = text.replace(f"'{k}'", "--" + k.replace("_", "-"))
        text = text.replace("'seed'", "--noise-seed").replace("'noise[", "--noise '")
        raise ConfigError(text) from None


def sub_step(settings) -> float:
    """The sampled loop's largest sub-step for a run's :class:`SolverSettings`: its fixed ``dt``,
    else (adaptive set-ups) ``dt`` if given, else :data:`DEFAULT_SUB_STEP`."""
    return settings.dt if settings.dt is not None else DEFAULT_SUB_STEP


__all__ = ["DEFAULT_SUB_STEP", "add_implementation_options", "implementation_from_args", "sub_step"]
