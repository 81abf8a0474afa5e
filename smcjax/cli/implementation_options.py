"""The CLI options of a digital implementation (issue 21), for any subcommand that simulates.

``add_implementation_options(parser)`` (JAX-free, in :mod:`smcjax.cli.parsers`) adds ``--sample-period``,
``--delay``, ``--noise KEY=SIGMA``,
``--velocity``, ``--quantization``, ``--force-limit``, ``--rate-limit``, ``--anti-windup`` and
``--noise-seed``; ``implementation_from_args(args)`` turns them into one validated
:class:`~smcjax.closedloop.implementation.Implementation` (``None`` without ``--sample-period``:
the continuous loop).  An implementation option without ``--sample-period`` is an error.
"""

from __future__ import annotations

import math

from smcjax.cli.options import parse_key_values
from smcjax.cli.parsers import add_implementation_options as add_implementation_options
from smcjax.closedloop.implementation import Implementation
from smcjax.errors import ConfigError
from smcjax.systems.actuator_limits import CONTINUOUS

#: the ``args`` attributes of the options, with their defaults (None = not given)
_OPTIONS = {"sample_period": None, "delay": None, "noise": [], "velocity": None, "quantization": None,
            "force_limit": None, "rate_limit": None, "anti_windup": None, "noise_seed": None}
#: the sub-step of the sampled loop when neither --dt nor the system's set-up gives a fixed step
DEFAULT_SUB_STEP = 1e-4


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
    """``--noise KEY=SIGMA`` (KEY q, qd, q[i], qd[i]; each once) as the ``noise`` mapping."""
    return parse_key_values(items, "--noise") or None


def implementation_from_args(args) -> Implementation | str | None:
    """The :class:`Implementation` the options describe, or ``None`` (continuous loop).

    ``--continuous``: :data:`~smcjax.systems.actuator_limits.CONTINUOUS` (the continuous loop even
    for a study file with an ``[implementation]`` table), refused with any implementation option.
    Errors name the option (``--delay: ...``)."""
    vals = {k: getattr(args, k, d) for k, d in _OPTIONS.items()}
    if getattr(args, "continuous", False):
        given = [k for k, d in _OPTIONS.items() if vals[k] not in (None, [], d)]
        if given:
            names = ", ".join("--" + k.replace("_", "-") for k in given)
            raise ConfigError(f"--continuous (the continuous loop) contradicts {names} (a digital implementation); "
                              "give one or the other")
        return CONTINUOUS
    if vals["sample_period"] is None:
        given = [k for k, d in _OPTIONS.items() if vals[k] not in (None, [], d)]
        if given:
            names = ", ".join("--" + k.replace("_", "-") for k in given)
            verb = "needs" if len(given) == 1 else "need"
            raise ConfigError(f"{names} {verb} --sample-period (the digital implementation is off without it)")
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
