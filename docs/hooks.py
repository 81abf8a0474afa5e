"""MkDocs hooks: the notebooks join the site from ``notebooks/``, executed at small size.

* ``notebooks/*.ipynb`` (the committed sources, outside ``docs/``) are added to the site's files as
  ``notebooks/NAME.ipynb``, before mkdocs-jupyter turns them into pages, so that the kernel runs in
  ``notebooks/`` as ``tests/test_notebooks.py`` runs it.
* ``SMCJAX_DOCS_EXECUTE`` (default ``1``): ``0`` builds without executing the notebooks (their code,
  no outputs; what ``tests/test_docs.py`` does).  Executed, a failing cell fails the build
  (``allow_errors: false`` in ``mkdocs.yml``).
* The kernel inherits this process's environment, set here as ``tests/test_notebooks.py`` sets it:
  ``SMCJAX_NB_SCALE=small`` unless already set (``full`` runs the paper's horizons), the repository on
  ``PYTHONPATH``, the shared JAX compilation cache, ``EQX_ON_ERROR=nan`` — but matplotlib's inline backend
  (the test's ``MPLBACKEND=Agg`` would draw no figure into the page).
* Executed, every notebook page must show at least one figure, or the build fails: a figure that silently
  went missing (a backend, a ``plt.show`` dropped) is a failing page.
* A notebook whose optional packages are missing (05 needs MuJoCo, MJX and dm_control) is shown
  without executing it, with a note in the build log.
* The API reference's navigation comes from ``docs/gen_api.py`` (the same list of pages it writes).
"""

from __future__ import annotations

import importlib.util
import logging
import os
from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
#: notebooks that need optional packages: name -> modules (as in tests/test_notebooks.py)
NEEDS = {"05_robot_arm.ipynb": ("mujoco", "mujoco.mjx", "dm_control")}
#: how an executed figure appears in the page mkdocs-jupyter writes (nbconvert's lab template)
FIGURE = 'src="data:image/png;base64,'
INLINE_BACKEND = "module://matplotlib_inline.backend_inline"
log = logging.getLogger("mkdocs.hooks.smcjax")


def execute_notebooks() -> bool:
    """``SMCJAX_DOCS_EXECUTE``: 1 (default) executes the notebooks, 0 does not."""
    value = os.environ.get("SMCJAX_DOCS_EXECUTE", "1").strip().lower()
    if value not in ("0", "1", "false", "true", "no", "yes"):
        raise ValueError(f"SMCJAX_DOCS_EXECUTE must be 0 or 1, got {value!r}")
    return value in ("1", "true", "yes")


def _missing(name: str) -> list[str]:
    missing = []
    for module in NEEDS.get(name, ()):
        try:
            found = importlib.util.find_spec(module) is not None
        except ImportError:  # its parent package is missing
            found = False
        if not found:
            missing.append(module)
    return missing


def _api_nav() -> list:
    spec = importlib.util.spec_from_file_location("smcjax_docs_gen_api", ROOT / "docs" / "gen_api.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # defines the page list; writes nothing outside a build's gen-files run
    return module.nav()


_EXECUTED: set[str] = set()  # the notebooks this build executes


def on_config(config):
    jupyter = config.plugins["mkdocs-jupyter"]
    jupyter.config["execute"] = execute_notebooks()
    _EXECUTED.clear()
    if jupyter.config["execute"]:
        ignore = list(jupyter.config["execute_ignore"])
        for path in sorted(NB_DIR.glob("*.ipynb")):
            missing = _missing(path.name)
            if missing:
                log.info("notebooks/%s is shown without outputs: %s not installed", path.name, ", ".join(missing))
                ignore.append(f"*/{path.name}")
            else:
                _EXECUTED.add(f"notebooks/{path.name}")
        jupyter.config["execute_ignore"] = ignore
    os.environ.setdefault("SMCJAX_NB_SCALE", "small")
    os.environ["MPLBACKEND"] = INLINE_BACKEND  # the kernel's figures go into the page
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    cache = os.environ.get("SMCJAX_JAX_CACHE", str(ROOT / ".jax_cache"))
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.abspath(cache))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    os.environ.setdefault("EQX_ON_ERROR", "nan")
    for entry in config.nav:
        if isinstance(entry, dict) and "API reference" in entry:
            entry["API reference"] = _api_nav()
    return config


@event_priority(100)  # before mkdocs-jupyter's on_files, which turns .ipynb files into pages
def on_files(files, config):
    for path in sorted(NB_DIR.glob("*.ipynb")):
        files.append(File(f"notebooks/{path.name}", src_dir=str(ROOT), dest_dir=config.site_dir,
                          use_directory_urls=config.use_directory_urls))
    return files


def on_post_page(output, page, config):
    """An executed notebook's page without a figure fails the build."""
    if page.file.src_uri in _EXECUTED and FIGURE not in output:
        raise PluginError(f"{page.file.src_uri}: executed, but its page shows no figure")
    return output
