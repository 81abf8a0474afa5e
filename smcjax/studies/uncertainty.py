"""Uncertainty sets of the actual system's parameters, and reproducible draws from them.

The paper (Sect. 3) treats the actual parameters as unknown but bounded; Sect. 4.2 states the
set explicitly (±10 % on m₁, m₂, m₃ and ±5 % on g around the nominal values), Sect. 4.1 only
gives one actual draw (m_a = 6, g_a = 9.81, C_D,a = 0.47 against 5, 9, 0.6: "about 20 %" on m
and C_D and 9 % on g).  A draw of parameter j is

    p_j = c_j (1 + f_j ξ_j),   ξ_j ~ U(−1, 1)            (``dist="uniform"``, f_j = half-width)
                               ξ_j ~ N(0, 1) cut at ±3     (``dist="normal"``,  f_j = std. dev.)

with c_j the nominal value.  Draw i depends on (seed, i, j) only: its random bits come from
``fold_in(fold_in(key(seed), i), j)`` (threefry), so the chunk size, the number of devices and
resuming can never change a draw.

**Implementation parameters** (issue 21; :data:`~smcjax.closedloop.implementation.DRAWN_PARAMETERS`:
``delay``, ``force_limit``, ``noise:q``, ``noise:qd``) of a digital implementation may be drawn
too: a spread value for one of them is a fraction around the implementation's own value (as
above), or an absolute interval ``(lo, hi)`` in its unit (``--spread delay=0:2e-3``):

    p_j = (lo + hi)/2 + (hi − lo)/2 · ξ_j        (uniform: ξ_j ~ U(−1, 1); normal: ξ_j/3, cut at ±1)

They come after the actual system's parameters in ``names`` (:func:`with_implementation`), so
adding them never changes the physical draws of a seed.
"""

from __future__ import annotations

import dataclasses
import itertools
import statistics
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from smcjax.closedloop.implementation import DRAWN_PARAMETERS
from smcjax.errors import ConfigError

DISTRIBUTIONS: tuple[str, ...] = ("uniform", "normal")
#: the normal distribution is truncated at ± this many standard deviations
NORMAL_TRUNCATION = 3.0
#: a spread per paper system that contains the paper's own actual draw (Sects. 4.1, 4.2)
DEFAULT_SPREADS: dict[str, dict[str, float]] = {
    "spherical-pendulum": {"m": 0.2, "g": 0.1, "cd": 0.25},
    "triple-pendulum": {"m1": 0.1, "m2": 0.1, "m3": 0.1, "g": 0.05},
}
MAX_SEED = 2**31 - 1
#: |z_j| ≥ 1 − this counts as "on the bound" of a :class:`ParameterBox`
BOUND_TOL = 1e-9
#: a search simulates the 2^d corners of its box when 2^d is at most this (``corners="auto"``)
MAX_CORNERS = 64


def default_spread(example) -> dict[str, float]:
    """The spread a sweep/tuning draws from when none is given: :data:`DEFAULT_SPREADS` for the
    paper's systems, else the example's own ``default_spread`` (e.g. an MJCF or study-file system)."""
    return dict(DEFAULT_SPREADS.get(example.name) or getattr(example, "default_spread", None) or {})


def check_spread(example, spread: Mapping[str, float], dist: str = "uniform") -> dict[str, float]:
    """``spread`` checked against ``example``'s parameters (names, fractions in range), as a dict
    (for tuning, which draws the actual system's parameters only)."""
    drawn = sorted(set(spread) & set(DRAWN_PARAMETERS))
    if drawn:
        raise ConfigError(f"--spread {', '.join(drawn)}: drawn implementation parameters are for sweeps and the "
                          "worst-case search; tuning draws the actual system's parameters only (give the "
                          "implementation's value, e.g. --delay, --force-limit)")
    UncertaintySet(example.actual_keys, dict(example.nominal_params), dict(spread), dist)
    return {k: float(v) for k, v in spread.items()}


def check_seed(seed) -> int:
    if isinstance(seed, bool) or int(seed) != seed or not 0 <= int(seed) <= MAX_SEED:
        raise ConfigError(f"seed must be an integer in [0, {MAX_SEED}], got {seed!r}")
    return int(seed)


@dataclasses.dataclass(frozen=True)
class UncertaintySet:
    """Box (uniform) or truncated-normal uncertainty around ``center`` (see the module docstring).

    ``names`` lists every actual parameter of the system in a fixed order (the order fixes the
    random stream of each parameter); parameters without a spread stay at their ``center`` value.
    """

    names: tuple[str, ...]
    center: Mapping[str, float]
    spread: Mapping[str, float]
    dist: str = "uniform"
    #: absolute supports (lo, hi) of some names (implementation parameters; module docstring)
    intervals: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "center", {k: float(self.center[k]) for k in self.names})
        object.__setattr__(self, "spread", {k: float(v) for k, v in self.spread.items()})
        object.__setattr__(self, "intervals", {k: (float(v[0]), float(v[1])) for k, v in self.intervals.items()})
        for k, (lo, hi) in self.intervals.items():
            if k not in self.names:
                raise ConfigError(f"--spread: unknown parameter {k}; allowed: {', '.join(self.names)}")
            if k in self.spread:
                raise ConfigError(f"--spread {k}: give a fraction or an interval, not both")
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise ConfigError(f"--spread {k}={lo:g}:{hi:g}: the interval needs finite lo <= hi")
        if self.dist not in DISTRIBUTIONS:
            raise ConfigError(f"dist must be one of {', '.join(DISTRIBUTIONS)}, got {self.dist!r}")
        unknown = sorted(set(self.spread) - set(self.names))
        if unknown:
            raise ConfigError(
                f"--spread: unknown parameter(s) {', '.join(unknown)}; allowed: {', '.join(self.names)}"
            )
        reach = NORMAL_TRUNCATION if self.dist == "normal" else 1.0
        for k, f in self.spread.items():
            if not (np.isfinite(f) and 0.0 <= f * reach < 1.0):
                bound = "1" if reach == 1.0 else f"1/{NORMAL_TRUNCATION:g}"
                raise ConfigError(
                    f"--spread {k}={f}: the fraction must lie in [0, {bound}) for dist={self.dist} "
                    f"so that every draw keeps the sign of the nominal value"
                )
        for k in self.names:
            if not np.isfinite(self.center[k]):
                raise ConfigError(f"center value of {k} must be finite, got {self.center[k]}")

    @property
    def drawn(self) -> tuple[str, ...]:
        """The parameters that actually vary (spread > 0), in ``names`` order."""
        return tuple(k for k in self.names if self.spread.get(k, 0.0) > 0
                     or (k in self.intervals and self.intervals[k][1] > self.intervals[k][0]))

    def bounds(self) -> dict[str, tuple[float, float]]:
        """Support of each parameter (the box for uniform; ±3σ for the truncated normal; an
        interval as given)."""
        reach = NORMAL_TRUNCATION if self.dist == "normal" else 1.0
        out = {}
        for k in self.names:
            if k in self.intervals:
                out[k] = self.intervals[k]
                continue
            c, f = self.center[k], self.spread.get(k, 0.0)
            lo, hi = c * (1 - f * reach), c * (1 + f * reach)
            out[k] = (min(lo, hi), max(lo, hi))
        return out

    def sample(self, seed: int, indices: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
        """Parameter values (float64 NumPy arrays) of the draws with these indices."""
        xi = standard_draws(seed, indices, len(self.names), self.dist)
        reach = NORMAL_TRUNCATION if self.dist == "normal" else 1.0
        out = {}
        for j, k in enumerate(self.names):
            if k in self.intervals:
                lo, hi = self.intervals[k]
                out[k] = 0.5 * (lo + hi) + 0.5 * (hi - lo) * xi[:, j] / reach
            else:
                out[k] = self.center[k] * (1.0 + self.spread.get(k, 0.0) * xi[:, j])
        return out

    def to_dict(self) -> dict:
        out = {"names": list(self.names), "center": dict(self.center),
               "spread": dict(self.spread), "dist": self.dist}
        if self.intervals:  # kept out otherwise (the configuration hashes of earlier sweeps stay)
            out["intervals"] = {k: list(v) for k, v in self.intervals.items()}
        return out

    def spread_argument(self) -> dict:
        """The ``spread`` mapping that rebuilds this set: fractions, and intervals as (lo, hi)."""
        return {**self.spread, **{k: tuple(v) for k, v in self.intervals.items()}}


#: :func:`unit_uniforms` computes at least this many draws' bits per call (one compiled program for
#: the small counts of tune's training and held-out sets; measured ~1.5 s per compile on 2 cores)
DRAW_BUCKET = 64


@jax.jit
def _bits(key, indices, params):
    def one(i):
        k = jax.random.fold_in(key, i)
        return jax.vmap(lambda j: jax.random.bits(jax.random.fold_in(k, j), (2,), jnp.uint32))(params)

    return jax.vmap(one)(indices)


def unit_uniforms(seed: int, indices, n_params: int) -> np.ndarray:
    """u ∈ (0, 1) with 53 random bits, shape (len(indices), n_params); depends on (seed, i, j) only."""
    seed = check_seed(seed)
    idx = np.asarray(indices, dtype=np.int64)
    if idx.ndim != 1 or (idx.size and (idx.min() < 0 or idx.max() >= 2**32)):
        raise ConfigError("draw indices must be a 1-D array of integers in [0, 2**32)")
    if idx.size == 0:
        return np.zeros((0, n_params))
    key = jax.random.key(seed, impl="threefry2x32")
    # padded to a power of two (at least DRAW_BUCKET): one compile of _bits serves every count up to it
    # (draw i's bits depend on (seed, i, j) only, so the padding changes nothing)
    size = max(DRAW_BUCKET, 1 << (idx.size - 1).bit_length())
    padded = np.zeros(size, np.uint32)
    padded[:idx.size] = idx.astype(np.uint32)
    bits = np.asarray(_bits(key, jnp.asarray(padded), jnp.arange(n_params, dtype=jnp.uint32)))[:idx.size]
    hi = (bits[..., 0] >> np.uint32(5)).astype(np.float64)  # 27 bits
    lo = (bits[..., 1] >> np.uint32(6)).astype(np.float64)  # 26 bits
    return (hi * 2.0**26 + lo + 0.5) / 2.0**53


def standard_draws(seed: int, indices, n_params: int, dist: str) -> np.ndarray:
    """ξ: U(−1, 1) or N(0, 1) truncated at ±3, by inversion of the uniforms of :func:`unit_uniforms`."""
    u = unit_uniforms(seed, indices, n_params)
    if dist == "uniform":
        return 2.0 * u - 1.0
    if dist == "normal":
        nd = statistics.NormalDist()
        lo, hi = nd.cdf(-NORMAL_TRUNCATION), nd.cdf(NORMAL_TRUNCATION)
        inv = np.vectorize(nd.inv_cdf, otypes=[float])
        return inv(lo + u * (hi - lo)) if u.size else u
    raise ConfigError(f"dist must be one of {', '.join(DISTRIBUTIONS)}, got {dist!r}")


def split_spread(spread: Mapping | None) -> tuple[dict, dict]:
    """``(physical, implementation)`` parts of a spread mapping (implementation: the names of
    :data:`~smcjax.closedloop.implementation.DRAWN_PARAMETERS`)."""
    spread = dict(spread or {})
    impl = {k: v for k, v in spread.items() if k in DRAWN_PARAMETERS}
    phys = {k: v for k, v in spread.items() if k not in DRAWN_PARAMETERS}
    for k, v in phys.items():
        if isinstance(v, (tuple, list)):
            raise ConfigError(f"--spread {k}: an interval LO:HI is for the implementation parameters "
                              f"({', '.join(DRAWN_PARAMETERS)}); give {k} a fraction, e.g. {k}=0.1")
    return phys, impl


def with_implementation(names, center: Mapping[str, float], spread: Mapping | None, dist: str,
                        implementation) -> tuple[UncertaintySet, object]:
    """The uncertainty set of the actual parameters ``names`` and of the implementation parameters
    in ``spread`` (module docstring), and ``implementation`` prepared for them
    (:meth:`~smcjax.closedloop.implementation.Implementation.for_bounds`; unchanged without any).

    An implementation parameter's spread is a fraction around the implementation's value or an
    interval ``(lo, hi)``; without a digital implementation it is an error naming the option.
    """
    phys, impl = split_spread(spread)
    if not impl:
        return UncertaintySet(names, center, phys, dist), implementation
    if implementation is None:
        raise ConfigError(f"--spread {', '.join(impl)}: implementation parameters need a digital implementation "
                          "(--sample-period, implementation=..., or a study file's [implementation])")
    extra = [k for k in DRAWN_PARAMETERS if k in impl]
    fractions, intervals, centers = {}, {}, {}
    for k in extra:
        v = impl[k]
        nominal = implementation.nominal_value(k)
        if isinstance(v, (tuple, list)):
            if len(v) != 2:
                raise ConfigError(f"--spread {k}: an interval is two numbers LO:HI, got {v!r}")
            intervals[k] = (float(v[0]), float(v[1]))
            centers[k] = nominal if nominal is not None else 0.5 * (intervals[k][0] + intervals[k][1])
        else:
            if not nominal:
                raise ConfigError(f"--spread {k}={v}: a fraction needs a nonzero {k} in the implementation "
                                  f"(it is {nominal}); give an interval instead, e.g. {k}=LO:HI")
            fractions[k], centers[k] = float(v), nominal
    uset = UncertaintySet((*names, *extra), {**center, **centers}, {**phys, **fractions}, dist, intervals)
    bounds = uset.bounds()
    return uset, implementation.for_bounds({k: bounds[k] for k in extra})


def uses_corners(corners, d: int) -> bool:
    """Whether a search of a d-dimensional box simulates its 2^d corners: ``True``/``False`` as given,
    ``"auto"`` when 2^d ≤ :data:`MAX_CORNERS` (the one home of this rule: the worst-case search and
    robust tuning's inner search)."""
    if corners not in (True, False, "auto"):
        raise ConfigError(f"corners must be True, False or 'auto', got {corners!r}")
    return bool(corners) if corners != "auto" else 2 ** int(d) <= MAX_CORNERS


@dataclasses.dataclass(frozen=True)
class ParameterBox:
    """The searched box: ``drawn`` parameters in [lo, hi], the other ``names`` fixed at ``fixed``.

    Normalised coordinates z ∈ [−1, 1]^d: p_j = mid_j + half_j z_j.
    """

    names: tuple[str, ...]
    drawn: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    fixed: Mapping[str, float]

    @classmethod
    def from_uncertainty(cls, uset: UncertaintySet) -> ParameterBox:
        drawn = uset.drawn
        if not drawn:
            raise ConfigError("worst case: no parameter has a spread > 0; give --spread NAME=FRACTION "
                              f"for some of {', '.join(uset.names)}")
        b = uset.bounds()
        return cls(uset.names, drawn, tuple(b[k][0] for k in drawn), tuple(b[k][1] for k in drawn),
                   {k: uset.center[k] for k in uset.names if k not in drawn})

    @property
    def d(self) -> int:
        return len(self.drawn)

    @property
    def mid(self) -> np.ndarray:
        return 0.5 * (np.asarray(self.lo) + np.asarray(self.hi))

    @property
    def half(self) -> np.ndarray:
        return 0.5 * (np.asarray(self.hi) - np.asarray(self.lo))

    def params(self, z) -> dict:
        """Actual parameters of the K points z (K, d): JAX arrays (traced or not), shape (K,) each."""
        z = jnp.asarray(z)
        p = jnp.asarray(self.mid, z.dtype) + jnp.asarray(self.half, z.dtype) * z
        cols = {k: p[:, j] for j, k in enumerate(self.drawn)}
        return {k: cols[k] if k in cols else jnp.full(z.shape[:1], self.fixed[k], z.dtype) for k in self.names}

    def params_np(self, z) -> dict[str, np.ndarray]:
        """As :meth:`params`, float64 NumPy."""
        z = np.asarray(z, dtype=float)
        p = self.mid + self.half * z
        return {k: (p[..., self.drawn.index(k)] if k in self.drawn else np.full(z.shape[:-1], self.fixed[k]))
                for k in self.names}

    def z_of(self, params: Mapping[str, np.ndarray]) -> np.ndarray:
        """z (K, d) of parameter arrays (the inverse of :meth:`params_np`)."""
        p = np.stack([np.asarray(params[k], dtype=float) for k in self.drawn], axis=-1)
        return (p - self.mid) / self.half

    def corners(self) -> np.ndarray:
        """The 2^d vertices, (2^d, d) of ±1 (lexicographic: the first parameter varies slowest)."""
        return np.array(list(itertools.product((-1.0, 1.0), repeat=self.d)))

    def location(self, z) -> tuple[str, dict[str, str | None]]:
        """``("corner" | "face" | "interior", {name: "lo" | "hi" | None})`` of one point z (d,)."""
        z = np.asarray(z, dtype=float)
        at = {k: ("hi" if z[j] >= 1 - BOUND_TOL else "lo" if z[j] <= -1 + BOUND_TOL else None)
              for j, k in enumerate(self.drawn)}
        n_at = sum(v is not None for v in at.values())
        return ("corner" if n_at == self.d else "face" if n_at else "interior"), at

    def to_dict(self) -> dict:
        return {"searched": list(self.drawn), "lo": dict(zip(self.drawn, self.lo, strict=True)),
                "hi": dict(zip(self.drawn, self.hi, strict=True)), "fixed": dict(self.fixed),
                "coordinates": "z in [-1, 1]^d, p = (lo + hi)/2 + (hi - lo)/2 z"}


__all__ = ["BOUND_TOL", "DEFAULT_SPREADS", "DISTRIBUTIONS", "MAX_CORNERS", "NORMAL_TRUNCATION", "ParameterBox",
           "UncertaintySet", "check_spread", "default_spread", "split_spread", "standard_draws", "unit_uniforms",
           "uses_corners", "with_implementation"]
