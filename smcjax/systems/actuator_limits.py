"""A system's own actuator limits as the digital implementation's default force limit (issue 21).

An MJCF model says how much generalised force its actuators can apply: per driven joint the sum
over its joint actuators of min(max|ctrlrange| × |gear| when ``ctrllimited``, max|forcerange| when
``forcelimited``), capped by the joint's ``actuatorfrcrange``
(:meth:`smcjax.systems.mjcf.MjcfSystem.joint_table`; inf: unlimited).  When the sampled-data
implementation is on and gives no ``force_limit`` of its own, these limits clip F_k of Eq. (16)
(:mod:`smcjax.closedloop.implementation`); an explicit ``force_limit`` (argument, ``--force-limit``,
a study file's ``[implementation]``) overrides them.  The continuous loop never clips: there the
limits are only reported (``smcjax run`` compares max|Q^c + Q^u| with them).
"""

from __future__ import annotations

import numpy as np

from smcjax.closedloop.implementation import Implementation
from smcjax.errors import ConfigError
from smcjax.systems.loader import default_implementation

#: ``implementation=CONTINUOUS``: the continuous loop even when the system's description asks for a
#: digital implementation (``--continuous``; ``None`` means "the system's own")
CONTINUOUS = "continuous"
#: how :func:`force_limit_report` names the model's limits
MODEL_LIMITS = "the model's actuators (ctrlrange x gear, forcerange)"


def model_force_limits(example) -> np.ndarray | None:
    """The model's per-coordinate force limit (inf: unlimited), or ``None`` when the system has
    none (the paper's pendulums, a model without limited actuators)."""
    system = getattr(example, "system", None)
    if system is None or not hasattr(system, "force_limits"):
        return None
    limits = np.asarray(system.force_limits(), dtype=float)
    return limits if np.any(np.isfinite(limits)) else None


def implementation_for(example, implementation: Implementation | None = None) -> Implementation | None:
    """The implementation a study of ``example`` runs: ``implementation``, else the system's own
    (:func:`~smcjax.systems.default_implementation`: a study file's ``[implementation]``); when
    that is a digital implementation without a ``force_limit``, with the model's actuator limits
    (:func:`model_force_limits`) as its force limit (``force_limit_source="model"``, recorded).
    ``None`` with no implementation of the system's own, and :data:`CONTINUOUS`, give ``None`` (the
    continuous loop)."""
    if isinstance(implementation, str):
        if implementation != CONTINUOUS:
            raise ConfigError(f"implementation must be an Implementation, None (the system's own) or "
                              f"{CONTINUOUS!r}, got {implementation!r}")
        return None
    implementation = default_implementation(example) if implementation is None else implementation
    if implementation is None or implementation.force_limit is not None:
        return implementation
    limits = model_force_limits(example)
    if limits is None:
        return implementation
    return implementation.replace(force_limit=limits, force_limit_source="model")


def force_limit_report(example, implementation: Implementation | None) -> dict:
    """What force limit a run used and what the model offers: ``model`` (per coordinate, None:
    unlimited; ``None``: the model has no limits), ``used`` (per coordinate or None) and ``source``
    (``"model"``, ``"given"``, ``"none"``, or ``"continuous"``: the continuous loop does not clip)."""
    limits = model_force_limits(example)
    model = None if limits is None else [None if not np.isfinite(x) else float(x) for x in limits]
    if implementation is None:
        return {"model": model, "used": None, "source": "continuous"}
    used = implementation.to_dict()["force_limit"]
    source = "none" if used is None else implementation.force_limit_source
    return {"model": model, "used": used, "source": source}


def describe_force_limit(report: dict) -> str:
    """One line for the command line: which force limit clipped F_k, and the model's own."""
    def fmt(v):
        if v is None:
            return "unlimited"
        if isinstance(v, list):
            return "[" + ", ".join("inf" if x is None else f"{x:.4g}" for x in v) + "]"
        return f"{v:.4g}"

    model = "the model has no actuator limits" if report["model"] is None else \
        f"{MODEL_LIMITS}: {fmt(report['model'])}"
    if report["source"] == "continuous":
        return f"force limit: none (the continuous loop does not clip); {model}"
    if report["source"] == "model":
        return f"force limit: {fmt(report['used'])} from {MODEL_LIMITS} (--force-limit overrides)"
    if report["source"] == "given":
        return f"force limit: {fmt(report['used'])} (given; overrides the model's); {model}"
    return f"force limit: none; {model}"


__all__ = ["CONTINUOUS", "MODEL_LIMITS", "describe_force_limit", "force_limit_report", "implementation_for",
           "model_force_limits"]
