"""Early, named checks of user input (skipped for traced values so jit/vmap/grad still work)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import numpy as np

from smcjax.errors import ConfigError


def is_concrete(x) -> bool:
    """True when ``x`` holds a value now (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def require(
    owner: str,
    name: str,
    value,
    predicate: Callable[[np.ndarray], np.ndarray],
    allowed: str,
) -> None:
    """Raise :class:`ConfigError` naming ``owner.name`` and the allowed range if ``predicate`` fails.

    ``value`` may be a scalar or an array; every entry must satisfy ``predicate``.  Traced
    values are not checked (they are checked when the module is first built concretely).
    """
    if value is None or not is_concrete(value):
        return
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{owner}: '{name}' must be finite, got {arr.tolist()}")
    if not np.all(predicate(arr)):
        raise ConfigError(f"{owner}: '{name}' = {arr.tolist()} is out of range; allowed: {allowed}")


def require_less(owner: str, low_name: str, low, high_name: str, high) -> None:
    """Raise unless ``low < high`` elementwise (e.g. μ_m < μ_M, Eq. (28))."""
    if not (is_concrete(low) and is_concrete(high)):
        return
    lo, hi = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    if not np.all(lo < hi):
        raise ConfigError(
            f"{owner}: need 0 < {low_name} < {high_name}, got {low_name} = {lo.tolist()}, "
            f"{high_name} = {hi.tolist()}"
        )


def require_shape(owner: str, name: str, value, n: int) -> None:
    """Raise unless ``value`` is a scalar or a vector of length ``n``."""
    shape = np.shape(value)
    if shape not in ((), (n,)):
        raise ConfigError(f"{owner}: '{name}' must be a scalar or have shape ({n},), got shape {shape}")
