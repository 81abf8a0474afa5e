"""The digital implementation of a controller: one validated value (issue 21).

A real controller of the paper's closed loop (nominal Eq. (13), actual Eq. (16), compensator
u(e, ė, ∫e) of Sect. 3) runs on a computer at a fixed rate, reads noisy sensors, acts after a
computation delay, and its actuators saturate.  :class:`Implementation` describes that; it is
passed as ``implementation=`` to :func:`smcjax.closedloop.simulate.simulate` and to
:func:`smcjax.batch.sampled.simulate_sampled_batch_from_params`, and recorded in outputs
(:meth:`Implementation.to_dict`).  The semantics (the contract, implemented by
:mod:`smcjax.closedloop.sampled`):

* ``sample_period`` Ts: at t_k = t0 + k·Ts the controller reads the actual state (q_c, q̇_c) and
  the nominal reference state (q, q̇, exact: the controller's own model), forms e_k = q_c − q
  (Eq. (17)), ė_k and the discrete integral I_k = Ts·Σ_{j<k} e_j (I_0 = 0) in place of ∫e;
  controller-internal states (super-twisting) advance by forward Euler at Ts; u_k is the same law
  (e.g. Eqs. (34)-(35), (57)) and the force on the actual system is F_k = Q^c(t_k) + M(t_k)·u_k
  (Eq. (16), Q^c of Eq. (8) from the nominal state, M the nominal mass matrix), held constant
  (zero-order hold) on [t_k, t_{k+1}).  The nominal model runs continuously with its own Q^c(t).
* ``delay`` τ ≥ 0 s: F_k acts from t_k + τ; until then the previous force (τ = Ts is one sample of
  computation delay).  Before the first command acts the actuator holds F_{-1} = Q^c(t0) (u = 0).
* measurement noise (``noise``): additive Gaussian, per coordinate, on the measured q_c and q̇_c
  at the samples (σ in the coordinate's units), from a counter-based PRNG keyed by
  (``seed``, draw index, sample index) (``jax.random.fold_in`` chains), so a draw's noise is
  reproducible and independent of batching and chunking; ``velocity="difference"`` takes q̇_c from
  the backward difference of the measured positions instead (at k = 0: the initial q̇_c(t0));
  ``quantization`` Δ rounds the measured positions to multiples of Δ (encoder resolution).
* actuator limits: ``force_limit`` clips each coordinate of F_k to [−F_max, F_max] (scalar or per
  coordinate), ``rate_limit`` bounds |F_k − F_{k−1}| ≤ r·Ts (N/s, applied before the clip);
  ``anti_windup="conditional"`` freezes I_i (and a per-coordinate controller state, e.g. the
  super-twisting v_i) while coordinate i saturates and the integration would push the commanded
  force further into saturation.

Numeric fields (``delay``, the noise σ, ``quantization``, ``force_limit``, ``rate_limit``) are
traced (vmap, draws, gradients); ``sample_period``, ``seed`` and the discrete choices are static
configuration.  ``delay_slots`` (static) is how many whole sample periods of delay the force
history holds; ``fractional_delay`` (static) says whether a period is split at t_k + τ mod Ts.
Both are derived from a concrete ``delay``; pass ``max_delay`` to size them for a delay that will
be traced (drawn or differentiated) later.

**Uncertain implementation parameters.**  A study may draw (sweep) or search (worst case) some of
the implementation's numbers per draw, next to the actual system's parameters: the names of
:data:`DRAWN_PARAMETERS` — ``delay`` τ (s), ``force_limit`` (one F_max for every coordinate),
``noise:q`` and ``noise:qd`` (one σ for every coordinate).  They travel in a draw's parameter
mapping under these names; :func:`split_drawn` takes them out before the system is built and
:meth:`Implementation.with_values` puts one draw's values into the implementation (traced: vmap
over draws, no recompile per draw).  A drawn ``delay`` needs the force history sized for its
largest value: :meth:`Implementation.for_bounds`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from smcjax._validation import is_concrete
from smcjax.errors import ConfigError

#: ``velocity`` choices
VELOCITY_MODES = ("measured", "difference")
#: ``anti_windup`` choices
ANTI_WINDUP_MODES = ("none", "conditional")
#: where ``force_limit`` came from: given (argument, --force-limit, study file), or the MJCF model's
#: actuators (ctrlrange × gear, forcerange; :func:`smcjax.systems.actuator_limits.implementation_for`)
FORCE_LIMIT_SOURCES = ("given", "model")
_NOISE_KEY = re.compile(r"^(q|qd)(?:\[(\d+)\])?$")
#: implementation parameters a study may draw per draw (name -> unit and meaning); see the module docstring
DRAWN_PARAMETERS: dict[str, str] = {
    "delay": "s: the computation delay tau (F_k acts from t_k + tau)",
    "force_limit": "force units (N or N m): one F_max for every coordinate",
    "noise:q": "coordinate units: one sigma of the measured positions for every coordinate",
    "noise:qd": "coordinate units per s: one sigma of the measured velocities for every coordinate",
}
#: the Implementation field each drawn parameter replaces
_DRAWN_FIELD = {"delay": "delay", "force_limit": "force_limit", "noise:q": "noise_q", "noise:qd": "noise_qd"}


def _fail(name: str, value, allowed: str):
    raise ConfigError(f"Implementation: '{name}' = {value!r} is out of range; allowed: {allowed}")


def _check_array(name, value, predicate, allowed, *, optional=True, allow_inf=False):
    """``value`` as a float array (scalar or vector), checked when concrete; ``None`` kept
    (``allow_inf``: +inf entries allowed, e.g. an unlimited coordinate of a force limit)."""
    if value is None:
        if optional:
            return None
        _fail(name, value, allowed)
    # concrete values stay float64 NumPy arrays (exact in to_dict and in the delay's slot count,
    # whatever jax_enable_x64 says); they become JAX arrays of the working precision where used
    arr = value if not is_concrete(value) else np.asarray(value, dtype=float)
    if jnp.ndim(arr) > 1:
        raise ConfigError(f"Implementation: '{name}' must be a scalar or a per-coordinate vector, "
                          f"got shape {jnp.shape(arr)}")
    if is_concrete(arr):
        a = np.asarray(arr, dtype=float)
        finite = np.isfinite(a) | (allow_inf & (a == np.inf))
        if not np.all(finite) or not np.all(predicate(a)):
            _fail(name, a.tolist(), allowed)
    return arr


def _noise_vectors(noise) -> tuple[Array | None, Array | None]:
    """``noise`` -> (σ_q, σ_qd): a mapping with keys ``q``, ``qd`` (scalar or per coordinate) or
    ``q[i]``, ``qd[i]`` (one coordinate; unset coordinates have σ = 0)."""
    if noise is None:
        return None, None
    if not isinstance(noise, Mapping):
        raise ConfigError(f"Implementation: 'noise' must be a mapping like {{'q': 1e-5, 'qd[2]': 1e-3}}, "
                          f"got {type(noise).__name__}")
    whole: dict[str, object] = {}
    single: dict[str, dict[int, float]] = {"q": {}, "qd": {}}
    for key, value in noise.items():
        m = _NOISE_KEY.match(str(key).strip())
        if m is None:
            raise ConfigError(f"Implementation: unknown noise key {key!r}; allowed: q, qd, q[i], qd[i]")
        base, idx = m.group(1), m.group(2)
        if idx is None:
            whole[base] = value
        else:
            single[base][int(idx)] = float(value)
    out = []
    for base in ("q", "qd"):
        if base in whole and single[base]:
            raise ConfigError(f"Implementation: noise key {base!r} given both whole and per coordinate")
        if single[base]:
            vec = np.zeros(max(single[base]) + 1)
            for i, v in single[base].items():
                vec[i] = v
            value = vec
        else:
            value = whole.get(base)
        out.append(_check_array(f"noise[{base}]", value, lambda a: a >= 0, ">= 0 (σ, coordinate units)"))
    return out[0], out[1]


class Implementation(eqx.Module):
    """Sampled-data implementation of the controller (see the module docstring for the semantics).

    ``Implementation(sample_period=1e-3, delay=0.0, noise={"q": 1e-5}, seed=0,
    velocity="measured", quantization=None, force_limit=None, rate_limit=None,
    anti_windup="none", max_delay=None)``.  Bad input raises :class:`~smcjax.errors.ConfigError`
    naming the parameter and its allowed range.
    """

    sample_period: float = eqx.field(static=True)
    delay: Array
    noise_q: Array | None
    noise_qd: Array | None
    quantization: Array | None
    force_limit: Array | None
    rate_limit: Array | None
    seed: int = eqx.field(static=True)
    velocity: str = eqx.field(static=True)
    anti_windup: str = eqx.field(static=True)
    delay_slots: int = eqx.field(static=True)
    fractional_delay: bool = eqx.field(static=True)
    max_delay: float | None = eqx.field(static=True)
    force_limit_source: str = eqx.field(static=True)

    def __init__(self, sample_period: float, delay=0.0, noise: Mapping | None = None, seed: int = 0,
                 velocity: str = "measured", quantization=None, force_limit=None, rate_limit=None,
                 anti_windup: str = "none", max_delay: float | None = None, force_limit_source: str = "given"):
        try:
            ts = float(sample_period)
        except (TypeError, ValueError):
            _fail("sample_period", sample_period, "a number > 0 (s)")
        if not (math.isfinite(ts) and ts > 0):
            _fail("sample_period", sample_period, "a finite number > 0 (s)")
        self.sample_period = ts
        d = _check_array("delay", delay, lambda a: a >= 0, ">= 0 (s)", optional=False)
        if jnp.ndim(d) != 0:
            raise ConfigError(f"Implementation: 'delay' must be a scalar (s), got shape {jnp.shape(d)}")
        self.delay = d
        self.noise_q, self.noise_qd = _noise_vectors(noise)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2**32:
            _fail("seed", seed, "an integer in [0, 2**32)")
        self.seed = int(seed)
        if velocity not in VELOCITY_MODES:
            _fail("velocity", velocity, " | ".join(VELOCITY_MODES))
        self.velocity = velocity
        if anti_windup not in ANTI_WINDUP_MODES:
            _fail("anti_windup", anti_windup, " | ".join(ANTI_WINDUP_MODES))
        self.anti_windup = anti_windup
        self.quantization = _check_array("quantization", quantization, lambda a: a > 0,
                                         "> 0 (position resolution, coordinate units) or None")
        self.force_limit = _check_array("force_limit", force_limit, lambda a: a > 0,
                                        "> 0 (N or N m, scalar or per coordinate; inf: that coordinate "
                                        "unlimited) or None", allow_inf=True)
        if force_limit_source not in FORCE_LIMIT_SOURCES:
            _fail("force_limit_source", force_limit_source, " | ".join(FORCE_LIMIT_SOURCES))
        self.force_limit_source = force_limit_source
        self.rate_limit = _check_array("rate_limit", rate_limit, lambda a: a > 0,
                                       "> 0 (force units per s, scalar or per coordinate) or None")
        if velocity == "difference" and self.noise_qd is not None and is_concrete(self.noise_qd) \
                and np.any(np.asarray(self.noise_qd) > 0):
            raise ConfigError("Implementation: noise on 'qd' has no effect with velocity='difference' "
                              "(q̇_c is the difference of the measured positions); give noise on 'q'")
        self.max_delay = None if max_delay is None else float(max_delay)
        if max_delay is not None:
            md = float(max_delay)
            if not (math.isfinite(md) and md >= 0):
                _fail("max_delay", max_delay, ">= 0 (s) or None")
            self.delay_slots = int(math.floor(md / ts)) + 1
            self.fractional_delay = True
        elif is_concrete(d):
            ratio = float(d) / ts
            whole = round(ratio)
            if abs(ratio - whole) <= 1e-9 * max(1.0, ratio):
                self.delay_slots, self.fractional_delay = int(whole), False
            else:
                self.delay_slots, self.fractional_delay = int(math.floor(ratio)) + 1, True
        else:
            raise ConfigError("Implementation: a traced 'delay' needs 'max_delay' (s) to size the force history")
        if max_delay is not None and is_concrete(d) and float(d) > float(max_delay) * (1 + 1e-12):
            _fail("delay", float(d), f"<= max_delay = {max_delay}")

    def check_dimension(self, n: int) -> None:
        """Raise unless every per-coordinate field is a scalar or has at most ``n`` entries
        (``noise`` from ``q[i]`` keys may be shorter: the rest are zero) / exactly ``n``."""
        for name in ("noise_q", "noise_qd"):
            v = getattr(self, name)
            if v is not None and jnp.ndim(v) == 1 and jnp.shape(v)[0] > n:
                raise ConfigError(f"Implementation: '{name}' has {jnp.shape(v)[0]} entries, the system has "
                                  f"{n} coordinates")
        for name in ("quantization", "force_limit", "rate_limit"):
            v = getattr(self, name)
            if v is not None and jnp.ndim(v) == 1 and jnp.shape(v)[0] != n:
                raise ConfigError(f"Implementation: '{name}' must be a scalar or have shape ({n},), "
                                  f"got shape {jnp.shape(v)}")

    def per_coordinate(self, name: str, n: int, dtype) -> Array | None:
        """Field ``name`` as an (n,) vector (a shorter noise vector padded with zeros)."""
        v = getattr(self, name)
        if v is None:
            return None
        v = jnp.asarray(v, dtype)
        if v.ndim == 0:
            return jnp.broadcast_to(v, (n,))
        if v.shape[0] < n:
            return jnp.concatenate([v, jnp.zeros((n - v.shape[0],), dtype)])
        return v

    def with_sample_period(self, sample_period: float) -> Implementation:
        """The same implementation at another sample period (concrete fields only; the delay
        history is re-sized for the new period)."""
        return self.replace(sample_period=sample_period)

    def replace(self, **changes) -> Implementation:
        """A new, validated implementation with some constructor arguments changed (concrete fields)."""
        noise = {k: v for k, v in (("q", self.noise_q), ("qd", self.noise_qd)) if v is not None}
        kw = dict(sample_period=self.sample_period, delay=self.delay, noise=noise or None, seed=self.seed,
                  velocity=self.velocity, quantization=self.quantization, force_limit=self.force_limit,
                  rate_limit=self.rate_limit, anti_windup=self.anti_windup, max_delay=self.max_delay,
                  force_limit_source=self.force_limit_source)
        return Implementation(**{**kw, **changes})

    def nominal_value(self, name: str) -> float | None:
        """The value of the drawn parameter ``name`` (:data:`DRAWN_PARAMETERS`) this implementation
        has (``None``: off); a :class:`~smcjax.errors.ConfigError` when it is per coordinate (a drawn
        value is one number for every coordinate)."""
        field = _drawn_field(name)
        v = getattr(self, field)
        if v is None:
            return None
        a = np.asarray(v, dtype=float)
        if a.ndim == 1 and not np.all(a == a[0]):
            raise ConfigError(f"Implementation: '{name}' is drawn as one value for every coordinate, but the "
                              f"implementation's {field} is per coordinate ({a.tolist()}); give a scalar")
        return float(a.reshape(-1)[0])

    def for_bounds(self, bounds: Mapping[str, tuple[float, float]]) -> Implementation:
        """This implementation prepared for drawn parameters with these supports (name -> (lo, hi),
        names of :data:`DRAWN_PARAMETERS`): the force history sized for the largest drawn delay
        (``max_delay`` = its hi); bad supports raise a :class:`~smcjax.errors.ConfigError` naming the
        parameter and its allowed range."""
        for name, (lo, hi) in bounds.items():
            _drawn_field(name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                _fail(name, (lo, hi), "finite lo <= hi")
            if name == "force_limit" and not lo > 0:
                _fail(name, (lo, hi), "> 0 (force units) over the whole support")
            if not lo >= 0:
                _fail(name, (lo, hi), ">= 0 over the whole support")
        if "noise:qd" in bounds and self.velocity == "difference":
            raise ConfigError("Implementation: 'noise:qd' has no effect with velocity='difference' (q̇_c is the "
                              "difference of the measured positions); draw 'noise:q' instead")
        if "delay" not in bounds:
            return self
        hi = max(float(bounds["delay"][1]), float(self.max_delay or 0.0))
        return self.replace(delay=min(float(self.delay), hi), max_delay=hi)

    def with_values(self, values: Mapping[str, Array]) -> Implementation:
        """This implementation with one draw's values of drawn parameters (name -> scalar, traced or
        not; names of :data:`DRAWN_PARAMETERS`).  Pure JAX (works under ``jax.vmap``/``jax.grad``);
        a drawn ``delay`` needs :meth:`for_bounds` first (a sized force history)."""
        out = self
        for name, value in values.items():
            field = _drawn_field(name)
            if field == "delay" and self.max_delay is None:
                raise ConfigError("Implementation: a drawn 'delay' needs the force history sized for its "
                                  "largest value; prepare the implementation with for_bounds({'delay': (lo, hi)})")
            value = jnp.asarray(value)
            if value.ndim != 0:
                raise ConfigError(f"Implementation: a drawn '{name}' is one scalar per draw, got shape {value.shape}")
            out = eqx.tree_at(lambda im, f=field: getattr(im, f), out, value, is_leaf=lambda x: x is None)
        return out

    @classmethod
    def from_dict(cls, record: Mapping) -> Implementation:
        """The implementation a :meth:`to_dict` record describes (``smcjax merge``, Dask workers)."""
        noise = {k: v for k, v in (record.get("noise") or {}).items() if v is not None}
        limit = record.get("force_limit")
        if isinstance(limit, list):  # null: an unlimited coordinate (to_dict writes inf as null)
            limit = [np.inf if v is None else v for v in limit]
        return cls(record["sample_period"], delay=record.get("delay", 0.0), noise=noise or None,
                   seed=record.get("seed", 0), velocity=record.get("velocity", "measured"),
                   quantization=record.get("quantization"), force_limit=limit,
                   rate_limit=record.get("rate_limit"), anti_windup=record.get("anti_windup", "none"),
                   max_delay=record.get("max_delay"), force_limit_source=record.get("force_limit_source", "given"))

    def to_dict(self) -> dict:
        """Plain Python values for JSON outputs (concrete values only)."""
        def plain(v):
            if v is None:
                return None
            a = np.asarray(v, dtype=float)
            return a.tolist()

        out = {
            "sample_period": self.sample_period,
            "delay": plain(self.delay),
            "noise": {"q": plain(self.noise_q), "qd": plain(self.noise_qd)},
            "seed": self.seed,
            "velocity": self.velocity,
            "quantization": plain(self.quantization),
            "force_limit": _unlimited_as_none(plain(self.force_limit)),
            "rate_limit": plain(self.rate_limit),
            "anti_windup": self.anti_windup,
            "zero_order_hold": True,
        }
        if self.max_delay is not None:  # a drawn delay: the force history's size (kept out otherwise)
            out["max_delay"] = self.max_delay
        if self.force_limit_source != "given":  # the model's actuator limits (kept out otherwise)
            out["force_limit_source"] = self.force_limit_source
        return out


def _unlimited_as_none(v):
    """inf (an unlimited coordinate) as None, so that the record is plain JSON."""
    if isinstance(v, list):
        return [None if x == math.inf else x for x in v]
    return v


def _drawn_field(name: str) -> str:
    if name not in _DRAWN_FIELD:
        raise ConfigError(f"unknown implementation parameter {name!r}; allowed: {', '.join(DRAWN_PARAMETERS)}")
    return _DRAWN_FIELD[name]


def split_drawn(params):
    """``(physical, drawn)``: a draw's parameter mapping without / with only the names of
    :data:`DRAWN_PARAMETERS` (``params`` not a mapping: ``(params, {})``)."""
    if not isinstance(params, Mapping):
        return params, {}
    physical = {k: v for k, v in params.items() if k not in _DRAWN_FIELD}
    drawn = {k: v for k, v in params.items() if k in _DRAWN_FIELD}
    return (params if not drawn else physical), drawn


__all__ = ["ANTI_WINDUP_MODES", "DRAWN_PARAMETERS", "FORCE_LIMIT_SOURCES", "VELOCITY_MODES", "Implementation",
           "split_drawn"]
