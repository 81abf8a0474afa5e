"""The tutorial notebooks (``notebooks/*.ipynb``): their own source, linted, and executed at small size.

The committed ``.ipynb`` files are the source (edit them in Jupyter or any editor); they are
committed without outputs, must be valid nbformat and ``ruff check notebooks/``-clean.

Each notebook reads ``SMCJAX_NB_SCALE`` in its first code cell; here it is ``small`` (short
horizons, few draws).  A notebook whose imports fail (e.g. a missing ``smcjax.studies.sweep``) fails the
test; only a notebook listed in ``NEEDS`` is skipped, naming the missing optional package (05 needs
MuJoCo and dm-control's Jaco model).  The notebooks end with ``assert`` cells, so a run that executes but
gives wrong numbers fails too.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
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
    "05_robot_arm.ipynb",
    "06_digital_implementation.ipynb",
)
#: notebooks that need optional packages: name -> (modules, reason shown when one is missing)
NEEDS = {"05_robot_arm.ipynb": (("mujoco", "mujoco.mjx", "dm_control"),
                                "the [mjx] extra (mujoco, mujoco-mjx) and dm-control (the Jaco model)")}
#: notebooks that take more than a minute at small size (CI's quick tier deselects them)
#: (06: 4-8 min at small size on 2 shared cores, load 10-12)
SLOW = {"05_robot_arm.ipynb", "06_digital_implementation.ipynb"}
CELL_TIMEOUT_S = 600
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _ruff() -> list[str]:
    """The ruff command: the ``ruff`` module of this interpreter (the ``test`` extra installs it), else PATH."""
    if subprocess.run([sys.executable, "-m", "ruff", "--version"], capture_output=True).returncode == 0:
        return [sys.executable, "-m", "ruff"]
    exe = shutil.which("ruff")
    if exe is None:
        pytest.fail("ruff is not installed: pip install -e '.[test]'", pytrace=False)
    return [exe]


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


def test_the_notebooks_are_the_listed_ones():
    on_disk = tuple(sorted(p.name for p in NB_DIR.glob("*.ipynb")))
    assert on_disk == NOTEBOOKS, "add a new notebook to NOTEBOOKS (and to docs/notebooks/index.md and mkdocs.yml's nav)"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_is_valid_and_committed_without_outputs(name):
    nb = nbformat.read(NB_DIR / name, as_version=4)
    ids = [c.get("id") for c in nb.cells]
    assert None not in ids and len(set(ids)) == len(ids), f"{name}: every cell needs its own id"
    nbformat.validate(nb)  # raises on an invalid notebook (after the id check: it repairs duplicates)
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3", f"{name}: kernel must be python3"
    dirty = [
        i for i, c in enumerate(nb.cells)
        if c.cell_type == "code" and (c.outputs or c.execution_count is not None)
    ]
    assert not dirty, (
        f"{name}: outputs or execution counts committed in cells {dirty}: "
        f"clear all outputs in Jupyter, or jupyter nbconvert --clear-output --inplace notebooks/{name}"
    )
    assert all(c.cell_type in ("code", "markdown") for c in nb.cells), f"{name}: raw cells"


def test_notebooks_are_ruff_clean():
    """``ruff check notebooks/`` with the project's settings (pyproject.toml), as CI runs it."""
    proc = subprocess.run(
        [*_ruff(), "check", "--no-cache", "--output-format", "concise", str(NB_DIR)],
        cwd=ROOT, capture_output=True, text=True,
    )
    assert proc.returncode == 0, f"ruff check notebooks/ failed:\n{proc.stdout}{proc.stderr}"
    assert "All checks passed" in proc.stdout, proc.stdout + proc.stderr


def _code_lines(source: str) -> int:
    """Lines of user code: not blank, not a comment, not a docstring delimiter line."""
    return sum(1 for line in source.splitlines() if (s := line.strip()) and not s.startswith(("#", '"""')))


def test_own_system_states_how_many_lines_the_user_writes():
    """02's "What you had to write" gives the number of code lines in its cells tagged ``user-code``."""
    nb = nbformat.read(NB_DIR / "02_your_own_system.ipynb", as_version=4)
    user = [c for c in nb.cells if "user-code" in c.metadata.get("tags", [])]
    assert len(user) == 3, "the 'What you write', set-up and 'Control and simulate' cells carry the tag user-code"
    (summary,) = [c for c in nb.cells if c.cell_type == "markdown" and c.source.startswith("## What you had to write")]
    stated = re.search(r"(\d+) lines of code", summary.source)
    assert stated is not None, "the summary cell must say 'N lines of code'"
    counted = sum(_code_lines(c.source) for c in user)
    assert int(stated.group(1)) == counted, f"02 says {stated.group(1)} lines, its user-code cells hold {counted}"


def _skip_without_extras(name: str) -> None:
    modules, reason = NEEDS.get(name, ((), ""))
    for module in modules:
        try:
            found = importlib.util.find_spec(module) is not None
        except ImportError:  # the parent package is missing
            found = False
        if not found:
            pytest.skip(f"{name} needs {reason}: {module} is not installed")


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in NOTEBOOKS])
def test_notebook_executes(name, monkeypatch):
    _skip_without_extras(name)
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
