"""SweepResult.to_dataframe() / .to_xarray() (issue 14): every value equals the array of results.npz,
the labels (draw, coordinate), units and the sweep configuration come along, and a missing
optional package is a ConfigError naming the analysis extra.

The sweep is test_sweep's set-up (spherical pendulum, diag-smc, 10 draws, 0.02 s), read back from
its folder with ``load_results``; the expected values are read from ``results.npz`` with NumPy.
"""

import dataclasses
import json
import os
import sys

import numpy as np
import pytest

from smcjax.closedloop.divergence import DIVERGENCE_REASONS
from smcjax.errors import ConfigError
from smcjax.studies.sweep import load_results, run_sweep
from tests.test_sweep import CONTROLLER, SETUP, SYSTEM


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("export") / "sweep")
    run_sweep(SYSTEM, CONTROLLER, out=out, **SETUP)
    with np.load(os.path.join(out, "results.npz"), allow_pickle=False) as z:
        npz = {k: z[k] for k in z.files if k != "metadata_json"}
    return load_results(out), npz


def planted(result):
    """A copy of the result with draw 3 marked diverged by the solver (status and reason set)."""
    arrays = {k: v.copy() for k, v in result.arrays.items()}
    arrays["diverged"][3] = True
    arrays["status"][3] = result.metadata["status_names"].index("max_steps_reached")
    arrays["divergence_reason"][3] = DIVERGENCE_REASONS.index("solver")
    return dataclasses.replace(result, arrays=arrays)


def test_metadata_units_are_concrete(sweep):
    arrays = sweep[0].metadata["arrays"]
    assert arrays["max_abs_error"]["unit"] == "m" and arrays["control_cost"]["unit"] == "m/s"
    assert arrays["max_abs_control"]["unit"] == "m/s^2" and arrays["integral_squared_error"]["unit"] == "m^2 s"
    assert arrays["max_abs_error"]["description"].startswith("max_t |e_i|")


def test_dataframe_round_trips_the_npz_arrays(sweep):
    pd = pytest.importorskip("pandas", reason="pandas (smcjax[analysis]) is not installed")
    result, npz = sweep
    df = result.to_dataframe()
    assert df.index.name == "draw" and np.array_equal(df.index.to_numpy(), npz["draw_index"])
    assert len(df) == 10 and "draw_index" not in df.columns
    assert list(df.columns[:3]) == ["param_m", "param_g", "param_cd"]
    coords = result.metadata["config"]["coordinates"]
    for k, v in npz.items():
        if k == "draw_index":
            continue
        if v.ndim == 1:
            col = df[k]
            got = col.cat.codes.to_numpy() if isinstance(col.dtype, pd.CategoricalDtype) else col.to_numpy()
            assert np.array_equal(got, v), k
            assert got.dtype.kind == v.dtype.kind or k in ("status", "divergence_reason"), k
        else:
            labels = coords if v.shape[1] == len(coords) else [f"phi{j + 1}" for j in range(v.shape[1])]
            for j, c in enumerate(labels):
                assert np.array_equal(df[f"{k}[{c}]"].to_numpy(), v[:, j]), (k, c)
    n_cols = sum(1 if v.ndim == 1 else v.shape[1] for k, v in npz.items() if k != "draw_index")
    assert df.shape[1] == n_cols
    assert df.attrs["units"]["max_abs_error[x]"] == "m" and df.attrs["units"]["param_m"] == "kg"
    assert df.attrs["units"]["param_g"] == "m/s^2" and df.attrs["units"]["diverged"] == "bool"
    assert df.attrs["config"] == result.metadata["config"]
    assert df.attrs["config_sha256"] == result.metadata["config_sha256"]
    assert set(df.attrs["units"]) == set(df.columns) == set(df.attrs["descriptions"])


def test_dataframe_flags_and_categories(sweep):
    pytest.importorskip("pandas", reason="pandas (smcjax[analysis]) is not installed")
    df = planted(sweep[0]).to_dataframe()
    assert df["diverged"].dtype == bool and df["diverged"].sum() == 1 and bool(df.loc[3, "diverged"])
    assert df.loc[3, "status"] == "max_steps_reached" and df.loc[0, "status"] == "successful"
    assert df.loc[3, "divergence_reason"] == "solver" and df.loc[0, "divergence_reason"] == "none"
    assert list(df["status"].cat.categories) == sweep[0].metadata["status_names"]
    assert df[~df["diverged"]].shape[0] == 9  # the usual filter works


def test_xarray_round_trips_the_npz_arrays(sweep):
    pytest.importorskip("xarray", reason="xarray (smcjax[analysis]) is not installed")
    result, npz = sweep
    ds = result.to_xarray()
    assert dict(ds.sizes) == {"draw": 10, "coordinate": 3, "constraint": 2}
    assert np.array_equal(ds["draw"].to_numpy(), npz["draw_index"])
    assert list(ds["coordinate"].to_numpy()) == ["x", "y", "z"]
    for k, v in npz.items():
        if k == "draw_index":
            continue
        assert np.array_equal(ds[k].to_numpy(), v) and ds[k].dtype == v.dtype, k
        assert ds[k].dims[0] == "draw", k
    assert ds["max_abs_error"].dims == ("draw", "coordinate")
    assert ds["final_constraint_residual"].dims == ("draw", "constraint")
    assert ds["max_abs_error"].attrs["units"] == "m" and ds["param_m"].attrs["units"] == "kg"
    assert ds["max_abs_error"].attrs["long_name"] == "max_t |e_i|"
    assert "units" not in ds["diverged"].attrs
    assert ds["status"].attrs["flag_meanings"].split() == result.metadata["status_names"]
    assert list(ds["status"].attrs["flag_values"]) == list(range(len(result.metadata["status_names"])))
    assert json.loads(ds.attrs["config_json"]) == result.metadata["config"]
    assert ds.attrs["system"] == SYSTEM and ds.attrs["controller"] == CONTROLLER and ds.attrs["seed"] == 7
    assert ds.attrs["t1"] == 0.02 and ds.attrs["dt"] == 1e-4 and "rtol" not in ds.attrs
    worst = ds["max_abs_error"].max("coordinate")  # labelled reductions work
    assert np.array_equal(worst.to_numpy(), npz["max_abs_error"].max(axis=1))
    assert float(ds["max_abs_error"].sel(coordinate="y", draw=4)) == npz["max_abs_error"][4, 1]


def test_xarray_survives_netcdf(sweep, tmp_path):
    xr = pytest.importorskip("xarray", reason="xarray (smcjax[analysis]) is not installed")
    pytest.importorskip("scipy", reason="scipy writes netCDF-3 for xarray here (no netCDF4/h5netcdf needed)")
    ds = planted(sweep[0]).to_xarray()
    path = str(tmp_path / "sweep.nc")
    ds.to_netcdf(path, engine="scipy")
    with xr.open_dataset(path, engine="scipy") as back:
        for k in ds.data_vars:
            assert np.array_equal(back[k].to_numpy(), ds[k].to_numpy()), k
        assert back["control_cost"].attrs["units"] == "m/s"
        assert json.loads(back.attrs["config_json"]) == sweep[0].metadata["config"]


@pytest.mark.parametrize("module, method", [("pandas", "to_dataframe"), ("xarray", "to_xarray")])
def test_missing_package_names_the_extra(sweep, monkeypatch, module, method):
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now raises ImportError
    with pytest.raises(ConfigError, match=rf"{method}\(\) needs {module}.*smcjax\[analysis\]"):
        getattr(sweep[0], method)()
