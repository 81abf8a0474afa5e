"""Sweep chunks sized from the work (issue 11 item 1) and the SolverSettings of a sweep (issue 10).

N draws with ``--chunk K`` are cut in ⌈N/K⌉ equal chunks, each padded only to a multiple of
LANES × devices, so a 64-draw sweep computes 64 lanes, not 1,008; results do not depend on K.
"""

import math

import numpy as np
import pytest

from smcjax.closedloop.settings import SolverSettings
from smcjax.errors import ConfigError
from smcjax.studies.sweep import LANES, ChunkLayout, run_sweep
from tests.test_sweep import CONTROLLER, SETUP, SYSTEM, assert_same


@pytest.mark.parametrize("draws", [1, 7, 8, 9, 10, 64, 999, 1000, 1001, 1024, 2500, 10_000])
@pytest.mark.parametrize("chunk", [1, 3, 4, 8, 100, 1000])
@pytest.mark.parametrize("devices", [1, 2, 3])
def test_layout_covers_every_draw_once_with_little_padding(draws, chunk, devices):
    layout = ChunkLayout(draws, chunk)
    assert layout.n_chunks == math.ceil(draws / chunk)
    parts = [layout.indices(c) for c in range(layout.n_chunks)]
    np.testing.assert_array_equal(np.concatenate(parts), np.arange(draws))
    assert all(len(p) == layout.per_chunk for p in parts[:-1]) and 1 <= len(parts[-1]) <= layout.per_chunk
    assert layout.per_chunk <= chunk
    lane = LANES * devices
    padded = layout.padded(devices)
    assert padded % lane == 0 and 0 <= padded - layout.per_chunk < lane  # < one lane group per chunk


def test_padded_sizes_at_the_default_chunk():
    # draws -> (chunks, lanes per chunk on 1 device, on 2 devices); before: 1,000 / 1,008 lanes per chunk
    expected = {8: (1, 8, 16), 64: (1, 64, 64), 1000: (1, 1000, 1008), 1024: (2, 512, 512),
                10_000: (10, 1000, 1008)}
    for draws, (chunks, one, two) in expected.items():
        layout = ChunkLayout(draws, 1000)
        assert (layout.n_chunks, layout.padded(1), layout.padded(2)) == (chunks, one, two), draws


def test_bad_layout_input_is_named():
    with pytest.raises(ConfigError, match="--chunk"):
        ChunkLayout(10, 0)
    with pytest.raises(ConfigError, match="--draws"):
        ChunkLayout(0, 10)
    with pytest.raises(ConfigError, match="--chunk"):
        ChunkLayout(10, 2.5)


def test_small_sweep_is_not_padded_to_the_chunk_and_does_not_depend_on_it():
    big = run_sweep(SYSTEM, CONTROLLER, **{**SETUP, "chunk": 1000})  # 10 draws: 16 lanes, not 1,000
    t = big.metadata["timing"]
    assert t["chunks_computed"] == 1 and t["padded_chunk"] == 16 and t["lanes_computed"] == 16
    assert big.metadata["config"]["chunk_layout"] == {"chunks": 1, "draws_per_chunk": 10}
    small = run_sweep(SYSTEM, CONTROLLER, **{**SETUP, "chunk": 3})  # chunks of 3, 3, 3, 1: 8 lanes each
    t = small.metadata["timing"]
    assert t["chunks_computed"] == 4 and t["padded_chunk"] == 8 and t["lanes_computed"] == 32
    for k in big.arrays:
        np.testing.assert_array_equal(small.arrays[k], big.arrays[k], err_msg=k)


def test_sweep_takes_one_solver_settings():
    settings = SolverSettings(t1=0.02, dt=1e-4)
    by_settings = run_sweep(SYSTEM, CONTROLLER, settings=settings,
                            **{k: v for k, v in SETUP.items() if k not in ("t1", "dt")})
    by_options = run_sweep(SYSTEM, CONTROLLER, **SETUP)
    assert_same(by_options.arrays, by_settings.arrays)
    sim = by_settings.metadata["config"]["simulation"]
    assert sim == {**settings.to_dict(), "method": None} == by_options.metadata["config"]["simulation"]
    with pytest.raises(ConfigError, match="either settings or dt, t1"):
        run_sweep(SYSTEM, CONTROLLER, settings=settings, **SETUP)
    with pytest.raises(ConfigError, match="rtol was given without atol"):  # not silently atol=1e-12
        run_sweep(SYSTEM, CONTROLLER, draws=2, rtol=1e-6)
    with pytest.raises(ConfigError, match="t1"):
        run_sweep(SYSTEM, CONTROLLER, draws=2, t1=float("inf"))
