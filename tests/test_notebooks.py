"""Execute every tutorial notebook (``notebooks/*.ipynb``) at small size, so they cannot rot.

Each notebook reads ``SMCJAX_NB_SCALE`` in its first code cell; here it is ``small`` (short
horizons, few draws).  A notebook whose imports fail (e.g. a missing ``smcjax.studies.sweep``) fails the
test: nothing is skipped.  The notebooks end with ``assert`` cells, so a run that executes but
gives wrong numbers fails too.  The committed ``.ipynb`` files must equal what
``notebooks/_build.py`` generates and carry no outputs.
"""

from __future__ import annotations

import importlib.util
import os
import re
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
NOTEBOOKS = (
    "01_quickstart.ipynb",
    "02_your_own_system.ipynb",
    "03_monte_carlo.ipynb",
    "04_gain_tuning.ipynb",
)
CELL_TIMEOUT_S = 600
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _load_builder():
    spec = importlib.util.spec_from_file_location("smcjax_notebook_build", NB_DIR / "_build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _kernel_env(monkeypatch) -> None:
    """The kernel inherits os.environ: small size, same interpreter, shared compilation cache."""
    monkeypatch.setenv("SMCJAX_NB_SCALE", "small")
    monkeypatch.setenv("PATH", os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    cache = os.environ.get("SMCJAX_JAX_CACHE", str(ROOT / ".jax_cache"))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", os.path.abspath(cache))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    # equinox's runtime errors are host callbacks, and JAX never writes a computation with a host
    # callback to the persistent cache; "nan" mode has none (a tripped check yields NaNs, which the
    # notebooks' own checks catch) so re-runs reuse compiled simulations.
    monkeypatch.setenv("EQX_ON_ERROR", "nan")


def test_every_notebook_is_generated_and_committed():
    builder = _load_builder()
    assert tuple(builder.NOTEBOOKS) == NOTEBOOKS
    for name in NOTEBOOKS:
        assert (NB_DIR / name).is_file(), f"{name} is missing: run python notebooks/_build.py"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_notebook_matches_generator_without_outputs(name):
    builder = _load_builder()
    committed = nbformat.read(NB_DIR / name, as_version=4)
    expected = builder.build(name)
    got = [(c.cell_type, c.source) for c in committed.cells]
    want = [(c.cell_type, c.source) for c in expected.cells]
    assert got == want, f"{name} differs from notebooks/_build.py: run python notebooks/_build.py"
    for cell in committed.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{name}: outputs committed"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_executes(name, monkeypatch):
    _kernel_env(monkeypatch)
    nb = nbformat.read(NB_DIR / name, as_version=4)
    code_cells = [c for c in nb.cells if c.cell_type == "code"]
    assert "SMCJAX_NB_SCALE" in code_cells[0].source, f"{name}: first code cell must read the size"
    client = NotebookClient(
        nb, timeout=CELL_TIMEOUT_S, kernel_name="python3", resources={"metadata": {"path": str(NB_DIR)}}
    )
    try:
        client.execute()
    except CellExecutionError as err:
        pytest.fail(f"{name} failed:\n{_ANSI.sub('', str(err))}", pytrace=False)
    outputs = "".join(
        o.get("text", "") for c in code_cells for o in c.outputs if o.output_type == "stream"
    )
    assert "all checks passed" in outputs, f"{name}: the final check cell did not run"
