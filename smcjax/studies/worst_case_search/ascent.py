"""Projected Adam ascent of the worst-case objective inside the box (z ∈ [−1, 1]^d)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax.numpy as jnp
import numpy as np
import optax

from smcjax.errors import ConfigError
from smcjax.studies.worst_case_search.objective import WorstCaseObjective


@dataclasses.dataclass
class AscentPath:
    """Iterates of :func:`ascend`: z (T+1, K, d), J (T+1, K), diverged (T+1, K); row T is the final point."""

    z: np.ndarray
    values: np.ndarray
    diverged: np.ndarray
    gradient_evaluations: int  # value_and_grad calls (each of K lanes)
    final_forward: bool  # whether row T needed its own forward batch (False: stopped, row T = row T−1)
    stopped_early: bool


def _adam(lr: float, steps: int):
    if not (lr > 0 and math.isfinite(lr)):
        raise ConfigError(f"worst case: lr must be finite and > 0, got {lr}")
    return optax.adam(optax.cosine_decay_schedule(lr, max(int(steps), 1), alpha=0.1))


def ascend(objective: WorstCaseObjective, controller, z0, *, steps: int, lr: float, scale: float,
           callback: Callable[[int, np.ndarray], None] | None = None,
           log: Callable[[str], None] | None = None, forward_program: str = "forward") -> AscentPath:
    """Projected Adam ascent of all K starts at once: ``z ← Π_[−1,1](z + Adam(∂J/∂z / J_ref))``.

    A start whose value or gradient is not finite (or whose run diverged) stays where it is from
    then on.  Stops early when no start moves any more (all held at the box's bounds by the
    projection).  ``scale`` = J_ref > 0.
    """
    z = np.clip(np.asarray(z0, dtype=float), -1.0, 1.0)
    opt = _adam(lr, steps)
    state = opt.init(jnp.asarray(z))
    active = np.ones(z.shape[0], dtype=bool)
    zs, vals, divs = [z], [], []
    stopped = False
    for t in range(int(steps)):
        v, g, div = objective.value_and_grad(z, controller, scale, log)
        vals.append(v)
        divs.append(div)
        if callback is not None:
            callback(t, v)
        active &= np.isfinite(v) & ~div & np.all(np.isfinite(g), axis=1)
        g = np.where(active[:, None], g, 0.0) / scale
        updates, state = opt.update(jnp.asarray(-g), state, jnp.asarray(z))
        z_new = np.where(active[:, None], np.clip(z + np.asarray(updates), -1.0, 1.0), z)
        moved = float(np.max(np.abs(z_new - z))) if z.size else 0.0
        z = z_new
        zs.append(z)
        if moved == 0.0:
            stopped = True
            break
    if stopped:
        vals.append(vals[-1])
        divs.append(divs[-1])
    else:
        v, div = objective.forward(z, controller, log, forward_program)
        vals.append(v)
        divs.append(div)
    return AscentPath(np.stack(zs), np.stack(vals), np.stack(divs), len(vals) - 1, not stopped, stopped)


__all__ = ["AscentPath", "ascend"]
