"""A sweep's per-draw arrays as a pandas ``DataFrame`` or an xarray ``Dataset``, labelled and with units.

pandas and xarray are optional (``pip install 'smcjax[analysis]'``); without them
:func:`to_dataframe` / :func:`to_xarray` raise a :class:`~smcjax.errors.ConfigError` naming the
extra.  Both read the arrays of ``results.npz`` as they are (nothing is recomputed or converted
beyond labelling):

* :func:`to_dataframe`: one row per draw, index ``draw`` (the draw index i of the sweep's random
  stream); one column per scalar array (``param_m``, ``diverged``, ``max_uncertainty_inf_norm``,
  ...) and one per component of a per-coordinate array, ``NAME[COMPONENT]`` (``max_abs_error[x]``,
  ``final_constraint_residual[phi1]``); ``status`` and ``divergence_reason`` are categoricals
  whose codes are the stored integers; ``df.attrs`` holds ``units`` and ``descriptions`` per column,
  the sweep ``config`` and its ``config_sha256``.
* :func:`to_xarray`: a ``Dataset`` with dimensions ``draw`` and ``coordinate`` (and ``constraint``
  for ``final_constraint_residual``), the draw indices and coordinate names as their coordinates;
  every variable carries ``units`` (none for booleans) and ``long_name``; ``status`` and
  ``divergence_reason`` carry CF ``flag_values`` / ``flag_meanings``.  The Dataset's attributes are
  the set-up as scalars (system, controller, seed, dist, t1, dt, rtol, atol, solver) and the whole
  configuration as JSON (``config_json``): netCDF attributes hold no nested dicts.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping

import numpy as np

from smcjax.closedloop.divergence import DIVERGENCE_REASONS
from smcjax.closedloop.metrics import METRIC_INFO
from smcjax.errors import ConfigError
from smcjax.studies.sweep.summary import EXTRA_INFO, PARAM_UNITS, metric_unit

EXTRA = "pip install 'smcjax[analysis]'"
#: integer arrays that index a list of names: array -> where the names come from
CATEGORIES = ("status", "divergence_reason")


def _require(module: str, method: str):
    """The optional module, or a ConfigError naming the ``analysis`` extra."""
    try:
        if module == "pandas":
            import pandas as mod  # optional extra smcjax[analysis]: only the DataFrame export needs it
        else:
            import xarray as mod  # optional extra smcjax[analysis]: only the Dataset export needs it
    except ImportError as err:
        raise ConfigError(f"SweepResult.{method}() needs {module}, which is not installed ({err}); install "
                          f"the analysis extra: {EXTRA}") from None
    return mod


def ordered_names(arrays: Mapping[str, np.ndarray], metadata: Mapping) -> list[str]:
    """The per-draw arrays to export, without ``draw_index``: parameters, metrics, then the rest as stored."""
    params = [f"param_{k}" for k in metadata["config"]["uncertainty"]["names"] if f"param_{k}" in arrays]
    metrics = [k for k in METRIC_INFO if k in arrays]
    rest = [k for k in arrays if k not in params and k not in metrics and k != "draw_index"]
    return params + metrics + rest


def array_unit(name: str, metadata: Mapping) -> str:
    """The unit of a per-draw array (a metric's from its coordinate unit, whatever smcjax wrote it)."""
    if name in METRIC_INFO:
        return metric_unit(name, metadata["config"]["coordinate_unit"])
    if name.startswith("param_"):
        return PARAM_UNITS.get(name[6:], "-")
    if name in EXTRA_INFO:
        return EXTRA_INFO[name][0]
    return metadata.get("arrays", {}).get(name, {}).get("unit", "-")


def array_description(name: str, metadata: Mapping) -> str:
    """What a per-draw array is (a metric's definition without its generic "(coordinate units ...)")."""
    if name in METRIC_INFO:
        return re.sub(r"\s*\(coordinate units[^)]*\)$", "", METRIC_INFO[name][0])
    if name.startswith("param_"):
        return f"actual-system parameter {name[6:]}"
    if name in EXTRA_INFO:
        return EXTRA_INFO[name][1]
    return metadata.get("arrays", {}).get(name, {}).get("description", name)


def components(name: str, value: np.ndarray, metadata: Mapping) -> tuple[str, list[str]]:
    """``(dimension, labels)`` of the second axis of a 2-D per-draw array."""
    coords = list(metadata["config"]["coordinates"])
    labels = metadata.get("arrays", {}).get(name, {}).get("components")
    if labels is None or len(labels) != value.shape[1]:
        per_coord = name in METRIC_INFO and METRIC_INFO[name][1]
        labels = coords if per_coord else [f"{name}{i}" for i in range(value.shape[1])]
    labels = [str(c) for c in labels]
    if labels == coords:
        return "coordinate", labels
    return ("constraint" if name == "final_constraint_residual" else f"{name}_component"), labels


def category_names(name: str, metadata: Mapping) -> list[str]:
    return list(metadata["status_names"]) if name == "status" else list(DIVERGENCE_REASONS)


def _draws(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    n = next(iter(arrays.values())).shape[0]
    return np.asarray(arrays["draw_index"]) if "draw_index" in arrays else np.arange(n)


def _categorical(pd, name: str, value: np.ndarray, metadata: Mapping):
    names = category_names(name, metadata)
    codes = np.asarray(value, dtype=np.int64)
    if codes.size and (codes.min() < 0 or codes.max() >= len(names)):  # an unknown code: keep the integers
        return value
    return pd.Categorical.from_codes(codes, categories=names)


def to_dataframe(arrays: Mapping[str, np.ndarray], metadata: Mapping):
    """One row per draw (see the module docstring); needs pandas."""
    pd = _require("pandas", "to_dataframe")
    columns, units, descriptions = {}, {}, {}
    for k in ordered_names(arrays, metadata):
        v = np.asarray(arrays[k])
        if v.ndim == 1:
            columns[k] = _categorical(pd, k, v, metadata) if k in CATEGORIES else v
            cols = [k]
        elif v.ndim == 2:
            _, labels = components(k, v, metadata)
            cols = [f"{k}[{c}]" for c in labels]
            columns.update({c: v[:, j] for j, c in enumerate(cols)})
        else:
            raise ConfigError(f"to_dataframe: array {k!r} has shape {v.shape}; only (N,) and (N, n) arrays fit a "
                              "table (use to_xarray)")
        for c in cols:
            units[c], descriptions[c] = array_unit(k, metadata), array_description(k, metadata)
    df = pd.DataFrame(columns, index=pd.Index(_draws(arrays), name="draw"))
    df.attrs.update(units=units, descriptions=descriptions, config=metadata["config"],
                    config_sha256=metadata.get("config_sha256"))
    return df


def dataset_attrs(metadata: Mapping) -> dict:
    """Scalar attributes of the Dataset (None left out: netCDF has no null) and the config as JSON."""
    cfg = metadata["config"]
    sim = cfg.get("simulation", {})
    attrs = {"title": f"smcjax sweep: {cfg['system']} / {cfg['controller']}", "format": cfg.get("format"),
             "system": cfg["system"], "controller": cfg["controller"], "seed": cfg.get("seed"),
             "draws": cfg.get("draws"), "dist": cfg["uncertainty"].get("dist"),
             "coordinate_unit": cfg["coordinate_unit"], "config_sha256": metadata.get("config_sha256"),
             "smcjax_version": metadata.get("versions", {}).get("smcjax"),
             **{k: sim.get(k) for k in ("t1", "dt", "rtol", "atol", "solver", "max_steps", "method")},
             "config_json": json.dumps(cfg, sort_keys=True)}
    return {k: v for k, v in attrs.items() if v is not None}


def to_xarray(arrays: Mapping[str, np.ndarray], metadata: Mapping):
    """A Dataset with dimensions draw, coordinate (see the module docstring); needs xarray."""
    xr = _require("xarray", "to_xarray")
    data_vars, coords = {}, {"draw": ("draw", _draws(arrays), {"long_name": "draw index i of the sweep"})}
    for k in ordered_names(arrays, metadata):
        v = np.asarray(arrays[k])
        dims = ("draw",)
        if v.ndim == 2:
            dim, labels = components(k, v, metadata)
            dims = ("draw", dim)
            coords.setdefault(dim, (dim, np.array(labels, dtype=str)))
        elif v.ndim != 1:
            dims = ("draw", *(f"{k}_axis{i}" for i in range(1, v.ndim)))
        attrs = {"long_name": array_description(k, metadata)}
        if v.dtype != bool:
            attrs["units"] = array_unit(k, metadata)
        if k in CATEGORIES:
            names = category_names(k, metadata)
            attrs.update(flag_values=np.arange(len(names), dtype=v.dtype), flag_meanings=" ".join(names))
        data_vars[k] = (dims, v, attrs)
    return xr.Dataset(data_vars, coords=coords, attrs=dataset_attrs(metadata))


__all__ = ["CATEGORIES", "EXTRA", "array_description", "array_unit", "category_names", "components",
           "dataset_attrs", "ordered_names", "to_dataframe", "to_xarray"]
