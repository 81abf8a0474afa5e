"""The files of a sweep folder, written so that a resume cannot mix sweeps.

``out/sweep.json`` holds the configuration (:mod:`smcjax.studies.sweep_config`);
``out/chunks/chunk_NNNNNN.npz`` one finished chunk each, written atomically (tmp file + rename);
``out/trajectories.npz`` the saved e(t), u(t); ``out/results.npz``, ``metadata.json`` and
``summary.json`` the finished sweep.  Every chunk file (and ``trajectories.npz``, index −1)
carries three checks besides its arrays:

* ``_sweep_config_sha256``: the SHA-256 of the configuration it was computed for;
* ``_chunk_index``: its chunk number c;
* ``_arrays_sha256``: SHA-256 over its arrays, sorted by name: name, dtype, shape, bytes.

``resume=True`` reuses a chunk file only when all three match (and it holds the expected draws);
otherwise it is recomputed, with a :class:`RuntimeWarning` naming the file and the reason, and
listed in ``metadata["resume"]["recomputed"]``.  Chunk files without a ``sweep.json`` are refused
(:class:`~smcjax.errors.ConfigError`): which sweep they belong to cannot be known.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import warnings
import zipfile
from collections.abc import Mapping

import numpy as np

from smcjax._io import write_json
from smcjax.errors import ConfigError
from smcjax.studies.sweep_config import FORMAT

CONFIG_FILE = "sweep.json"
#: the integrity entries of a chunk file (not per-draw arrays)
CHECK_KEYS = ("_sweep_config_sha256", "_chunk_index", "_arrays_sha256")
TRAJECTORY_INDEX = -1


@dataclasses.dataclass
class SweepResult:
    """Per-draw arrays (N leading), metadata, ``summary.json`` content and saved trajectories."""
    arrays: dict[str, np.ndarray]
    metadata: dict
    summary: dict | None
    trajectories: dict[str, np.ndarray] | None = None
    out: str | None = None
    complete: bool = True

    def params(self) -> dict[str, np.ndarray]:
        """The parameter draws, by name."""
        return {k: self.arrays[f"param_{k}"] for k in self.metadata["config"]["uncertainty"]["names"]}


def arrays_sha256(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over the arrays sorted by name: each one's name, dtype, shape and C-order bytes."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        v = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{v.dtype.str}|{v.shape}|".encode())
        h.update(v.tobytes())
    return h.hexdigest()


def save_npz_atomic(path: str, arrays: Mapping[str, np.ndarray]) -> None:
    """np.savez to ``path.tmp`` then rename: a reader sees the old file or the complete new one."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_checked(path: str, config_sha256: str, index: int, indices: np.ndarray, keys):
    """``(arrays, None)`` for a valid file of this sweep, else ``(None, reason)``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as err:  # truncated, not a zip, ...
        return None, f"unreadable ({type(err).__name__}: {err})"
    if not set(CHECK_KEYS) <= set(data):
        return None, "it carries no configuration hash / checksum (written by an older smcjax?)"
    checks = {k: data.pop(k) for k in CHECK_KEYS}
    if str(checks["_sweep_config_sha256"]) != config_sha256:
        return None, (f"it belongs to another sweep (configuration hash "
                      f"{str(checks['_sweep_config_sha256'])[:12]}…, this sweep's {config_sha256[:12]}…)")
    if int(checks["_chunk_index"]) != index:
        return None, f"it holds chunk {int(checks['_chunk_index'])}, not chunk {index}"
    if str(checks["_arrays_sha256"]) != arrays_sha256(data):
        return None, "its arrays do not match their checksum (edited or damaged)"
    if not set(keys) <= set(data) or not np.array_equal(data["draw_index"], indices):
        return None, "it holds other draws or arrays than this chunk's"
    return data, None


def _read_config(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as err:
        raise ConfigError(f"--resume: cannot read {path} ({err}); restore it or choose another --out") from None


class SweepStore:
    """A sweep folder (or nothing, for ``out=None``): check it, then read and write its files.

    :meth:`open` refuses a folder that holds another sweep, a finished sweep without ``resume``,
    chunk files without ``sweep.json`` and a folder of an older :data:`FORMAT`.
    """

    def __init__(self, out: str | None, config_sha256: str, *, resume: bool, writer: bool):
        self.out = out
        self.config_sha256 = config_sha256
        self.resume = bool(resume) and out is not None
        self.writer = bool(writer) and out is not None
        self.chunk_dir = None if out is None else os.path.join(out, "chunks")
        self.reused = 0
        self.recomputed: list[dict[str, str]] = []

    @classmethod
    def open(cls, out: str | None, config: dict, config_sha256: str, *, resume: bool,
             writer: bool) -> SweepStore:
        store = cls(out, config_sha256, resume=resume, writer=writer)
        if out is not None:
            store._check_folder(config, resume)
        return store

    def _check_folder(self, config: dict, resume: bool) -> None:
        out = self.out
        if os.path.exists(out) and not os.path.isdir(out):
            raise ConfigError(f"--out {out} is a file, not a folder")
        cfg_path = os.path.join(out, CONFIG_FILE)
        if os.path.exists(cfg_path):
            old = _read_config(cfg_path)
            if not resume:
                raise ConfigError(f"{out} already holds a sweep; pass --resume to continue it or "
                                  f"choose another --out")
            if old.get("format") != FORMAT:
                raise ConfigError(
                    f"--resume: {cfg_path} is format {old.get('format')!r}, this smcjax writes {FORMAT!r} "
                    f"(chunks sized from the work, checksummed chunk files); its chunks cannot be reused "
                    f"- run the sweep again into a new --out")
            diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
            if diff:
                raise ConfigError(f"--resume: {out} holds a different sweep (differs in: "
                                  f"{', '.join(diff)})")
            if self.writer:
                os.makedirs(self.chunk_dir, exist_ok=True)
            return
        chunks = sorted(glob.glob(os.path.join(self.chunk_dir, "chunk_*.npz")))
        if chunks:
            raise ConfigError(
                f"{out}: {len(chunks)} chunk file(s) in {self.chunk_dir} but no {CONFIG_FILE}, so "
                f"which sweep they belong to (seed, spreads, gains, ...) is unknown; restore "
                f"{cfg_path}, or delete {self.chunk_dir} to start over, or choose another --out")
        if resume:
            warnings.warn(f"--resume: {out} holds no sweep yet; starting a new one", RuntimeWarning,
                          stacklevel=4)
        if self.writer:
            try:
                os.makedirs(self.chunk_dir, exist_ok=True)
            except OSError as err:
                raise ConfigError(f"--out {out}: cannot create the folder ({err})") from None
            write_json(cfg_path, config)

    def chunk_path(self, c: int) -> str:
        return os.path.join(self.chunk_dir, f"chunk_{c:06d}.npz")

    def _load(self, path: str, index: int, indices: np.ndarray, keys) -> dict | None:
        if not (self.resume and os.path.exists(path)):
            return None
        data, why = read_checked(path, self.config_sha256, index, indices, keys)
        if why is not None:
            warnings.warn(f"--resume: recomputing {path}: {why}", RuntimeWarning, stacklevel=3)
            self.recomputed.append({"file": path, "reason": why})
        return data

    def _save(self, path: str, index: int, data: Mapping[str, np.ndarray]) -> None:
        if self.writer:
            save_npz_atomic(path, {**data, "_sweep_config_sha256": np.array(self.config_sha256),
                                   "_chunk_index": np.array(index, np.int64),
                                   "_arrays_sha256": np.array(arrays_sha256(data))})

    def load_chunk(self, c: int, indices: np.ndarray, keys) -> dict | None:
        """Chunk ``c`` when resuming and its file checks out, else None (to be computed)."""
        data = None if self.out is None else self._load(self.chunk_path(c), c, indices, keys)
        self.reused += data is not None
        return data

    def save_chunk(self, c: int, data: Mapping[str, np.ndarray]) -> None:
        if self.out is not None:
            self._save(self.chunk_path(c), c, data)

    def trajectories_path(self) -> str | None:
        return None if self.out is None else os.path.join(self.out, "trajectories.npz")

    def load_trajectories(self, indices: np.ndarray, ts: np.ndarray) -> dict | None:
        if self.out is None:
            return None
        data = self._load(self.trajectories_path(), TRAJECTORY_INDEX, indices, ("draw_index", "ts", "e", "u"))
        return data if data is not None and np.array_equal(data["ts"], ts) else None

    def save_trajectories(self, data: Mapping[str, np.ndarray]) -> None:
        if self.out is not None:
            self._save(self.trajectories_path(), TRAJECTORY_INDEX, data)

    def resume_info(self) -> dict:
        """What a resume reused and what it had to recompute (for the metadata)."""
        return {"resumed": self.resume, "chunks_reused": self.reused, "recomputed": list(self.recomputed)}

    def save_results(self, arrays: Mapping[str, np.ndarray], metadata: dict, summary: dict) -> None:
        """``results.npz`` (arrays + the metadata as JSON), ``metadata.json`` and ``summary.json``."""
        if not self.writer:
            return
        save_npz_atomic(os.path.join(self.out, "results.npz"),
                        {**arrays, "metadata_json": np.array(json.dumps(metadata))})
        write_json(os.path.join(self.out, "metadata.json"), metadata)
        write_json(os.path.join(self.out, "summary.json"), summary)


def load_results(path: str) -> SweepResult:
    """Load ``results.npz`` (or a sweep folder) with NumPy and json only."""
    folder = path if os.path.isdir(path) else os.path.dirname(path)
    file = os.path.join(path, "results.npz") if os.path.isdir(path) else path
    with np.load(file, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "metadata_json"}
        metadata = json.loads(str(z["metadata_json"]))
    summary = None
    sp = os.path.join(folder, "summary.json")
    if os.path.exists(sp):
        with open(sp) as f:
            summary = json.load(f)
    traj = None
    tp = os.path.join(folder, "trajectories.npz")
    if os.path.exists(tp):
        with np.load(tp, allow_pickle=False) as z:
            traj = {k: z[k] for k in z.files if k not in CHECK_KEYS}
    return SweepResult(arrays, metadata, summary, traj, folder, complete=True)


__all__ = ["CHECK_KEYS", "CONFIG_FILE", "SweepResult", "SweepStore", "arrays_sha256", "load_results",
           "read_checked", "save_npz_atomic"]
