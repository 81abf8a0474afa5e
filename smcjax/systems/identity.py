"""A system known by its content: where an example came from, a hash of it, and how to rebuild it.

Studies record :func:`system_record` (the paper's name, or the study file / MJCF file /
``module:attribute`` it was loaded from with a SHA-256 of the files it reads) so that another
process (``smcjax merge``, Dask workers, a resume) rebuilds the same system with
:func:`system_from_record` — and refuses, naming the file, when that file has changed since.
In-process compile caches key on :func:`system_key` (the content, not the name), so editing a
study file in a notebook and sweeping again compiles the new model.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import sys
from collections.abc import Mapping

from smcjax.errors import ConfigError
from smcjax.systems.loader import resolve_system, study_mjcf_path
from smcjax.systems.registry import PAPER_EXAMPLES, PaperExample

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

#: the kinds of :func:`system_record`
KINDS = ("paper", "file", "module", "python")


def _digest_files(paths) -> str:
    h = hashlib.sha256()
    for path in paths:
        h.update(os.path.basename(path).encode())
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def _files_of(path: str) -> list[str]:
    """The files a study file or MJCF file reads: itself and, for a study file, its MJCF model."""
    if path.lower().endswith(".toml"):
        try:
            with open(path, "rb") as f:
                data = tomllib.load(f)
            mjcf = data.get("system", {}).get("mjcf")
        except (OSError, tomllib.TOMLDecodeError, AttributeError):
            return [path]
        if isinstance(mjcf, str):
            return [path, study_mjcf_path(path, mjcf)]
    return [path]


def _module_file(spec: str) -> str | None:
    try:
        found = importlib.util.find_spec(spec.partition(":")[0])
    except (ImportError, ValueError):
        return None
    return found.origin if found is not None and found.origin and os.path.isfile(found.origin) else None


def content_digest(source: str) -> str | None:
    """SHA-256 of what ``source`` (a file path or ``module:attribute``) builds its system from; None
    when there is nothing on disk to hash."""
    if os.path.isfile(source):
        return _digest_files(_files_of(source))
    path = _module_file(source)
    return None if path is None else _digest_files([path])


def system_record(example: PaperExample) -> dict:
    """Where ``example`` comes from: ``{"name", "kind", "source", "sha256"}`` (JSON-ready).

    ``kind``: ``"paper"`` (one of :data:`~smcjax.systems.registry.PAPER_EXAMPLES`), ``"file"``
    (a study file or MJCF file, ``source`` its absolute path), ``"module"`` (``module:attribute``)
    or ``"python"`` (built in this process with no source: it cannot be rebuilt elsewhere).
    """
    if PAPER_EXAMPLES.get(example.name) is example:
        return {"name": example.name, "kind": "paper", "source": example.name, "sha256": None}
    source = getattr(example, "source", "") or ""
    if source and os.path.isfile(source):
        return {"name": example.name, "kind": "file", "source": os.path.abspath(source),
                "sha256": content_digest(source)}
    if source and ":" in source:
        return {"name": example.name, "kind": "module", "source": source, "sha256": content_digest(source)}
    return {"name": example.name, "kind": "python", "source": None, "sha256": None}


def system_from_record(record: Mapping) -> PaperExample:
    """The example a :func:`system_record` describes, rebuilt in this process (a clear error when its
    files changed since the record was made, or when it was built in Python without a source)."""
    kind = record.get("kind")
    if kind not in KINDS:
        raise ConfigError(f"system record: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if kind == "paper":
        return resolve_system(record["name"])
    if kind == "python":
        raise ConfigError(f"system {record.get('name')!r} was built in Python without a source (a study file, "
                          "MJCF file or module:attribute): pass the example itself, or give it a source")
    source = record["source"]
    if kind == "file" and not os.path.isfile(source):
        raise ConfigError(f"system {record.get('name')!r}: its file {source} no longer exists")
    now = content_digest(source)
    if record.get("sha256") is not None and now != record["sha256"]:
        raise ConfigError(f"system {record.get('name')!r}: {source} has changed since this study ran "
                          f"(sha256 {record['sha256'][:12]}... then, {str(now)[:12]}... now); restore it or "
                          "start a new study")
    return resolve_system(source)


def system_key(example: PaperExample) -> str:
    """A key of ``example``'s content for in-process caches: the record (with its hash) and the
    parameters; a system built in Python without a source is keyed by the object itself."""
    record = system_record(example)
    if record["kind"] == "python":
        return f"python:{id(example)}"
    return json.dumps([record, dict(example.nominal_params), dict(example.actual_params)], sort_keys=True,
                      default=repr)


__all__ = ["KINDS", "content_digest", "system_from_record", "system_key", "system_record"]
