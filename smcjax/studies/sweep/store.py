"""The files of a sweep folder, written so that a resume cannot mix sweeps.

``out/sweep.json`` holds the configuration (:mod:`smcjax.studies.sweep.config`);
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

Several processes may share one folder (``--shard K/N``, :meth:`SweepStore.open` with
``join=True``): the first to arrive creates ``sweep.json`` atomically (written to a file of its
own, then hard-linked into place, which fails if the name exists), the others verify theirs
equals it.  Each chunk has one writer; temporary files are per process.  ``shards/`` holds one
JSON record per shard (its timing); :meth:`SweepStore.verify_chunks` is what ``smcjax merge``
checks before it assembles the results.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import secrets
import time
import warnings
import zipfile
from collections.abc import Mapping

import numpy as np

from smcjax._io import write_json
from smcjax.errors import ConfigError
from smcjax.studies.sweep import export as sweep_export
from smcjax.studies.sweep.config import FORMAT, config_differences

CONFIG_FILE = "sweep.json"
SHARD_DIR = "shards"
#: the integrity entries of a chunk file (not per-draw arrays)
CHECK_KEYS = ("_sweep_config_sha256", "_chunk_index", "_arrays_sha256")
TRAJECTORY_INDEX = -1


@dataclasses.dataclass
class SweepResult:
    """Per-draw arrays (N leading), metadata, ``summary.json`` content and saved trajectories;
    :meth:`to_dataframe` / :meth:`to_xarray` label them for pandas / xarray."""
    arrays: dict[str, np.ndarray]
    metadata: dict
    summary: dict | None
    trajectories: dict[str, np.ndarray] | None = None
    out: str | None = None
    complete: bool = True

    def params(self) -> dict[str, np.ndarray]:
        """The parameter draws, by name."""
        return {k: self.arrays[f"param_{k}"] for k in self.metadata["config"]["uncertainty"]["names"]}

    def to_dataframe(self):
        """A pandas ``DataFrame``, one row per draw (index ``draw``): ``param_*``, every metric with one
        column per coordinate (``max_abs_error[x]``), the flags; units, descriptions and the config in
        ``df.attrs`` (:func:`smcjax.studies.sweep.export.to_dataframe`; needs ``smcjax[analysis]``)."""
        return sweep_export.to_dataframe(self.arrays, self.metadata)

    def to_xarray(self):
        """An xarray ``Dataset`` with dimensions ``draw`` and ``coordinate``, units and long names per
        variable, the sweep's set-up in its attrs (:func:`smcjax.studies.sweep.export.to_xarray`; needs
        ``smcjax[analysis]``)."""
        return sweep_export.to_xarray(self.arrays, self.metadata)


def arrays_sha256(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over the arrays sorted by name: each one's name, dtype, shape and C-order bytes."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        v = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{v.dtype.str}|{v.shape}|".encode())
        h.update(v.tobytes())
    return h.hexdigest()


class IncompleteSweepError(ConfigError):
    """A sweep folder lacks chunks (or holds invalid ones): ``missing`` lists ``(chunk, reason)``."""

    def __init__(self, message: str, missing: list[tuple[int, str]]):
        super().__init__(message)
        self.missing = missing


def tmp_name(path: str) -> str:
    """A temporary name next to ``path`` that no other process (or thread) uses."""
    return f"{path}.{os.getpid()}-{secrets.token_hex(4)}.tmp"


def save_npz_atomic(path: str, arrays: Mapping[str, np.ndarray]) -> None:
    """np.savez to a private tmp file then rename: a reader sees the old file or the complete new one."""
    tmp = tmp_name(path)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def create_json_exclusive(path: str, obj) -> bool:
    """Create ``path`` holding ``obj`` unless it exists; True if this call created it.

    The JSON is written completely to a private file, then ``os.link``-ed to ``path``: the link
    fails if ``path`` exists, so of several processes exactly one creates it and nobody ever reads
    a partial file.  Where the file system has no hard links, ``O_CREAT | O_EXCL`` decides instead
    (readers then retry a partial file, :func:`read_config`).
    """
    tmp = tmp_name(path)
    write_json(tmp, obj)
    try:
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    except OSError:  # no hard links here (some network / FUSE file systems)
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with open(tmp, "rb") as src, os.fdopen(fd, "wb") as dst:
            dst.write(src.read())
            dst.flush()
            os.fsync(dst.fileno())
        return True
    finally:
        os.remove(tmp)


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


def read_config(path: str, option: str = "--resume", wait_s: float = 0.0) -> dict:
    """``sweep.json`` as a dict; retried for ``wait_s`` seconds (a file another process is writing)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            with open(path) as f:
                return json.load(f)
        except (OSError, ValueError) as err:
            if time.monotonic() >= deadline:
                raise ConfigError(f"{option}: cannot read {path} ({err}); restore it or choose another "
                                  f"--out") from None
        time.sleep(0.1)


def chunk_ranges(chunks) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"``."""
    out, run = [], []
    for c in sorted(chunks):
        if run and c != run[-1] + 1:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
            run = []
        run.append(c)
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ", ".join(out)


class SweepStore:
    """A sweep folder (or nothing, for ``out=None``): check it, then read and write its files.

    :meth:`open` refuses a folder that holds another sweep, a finished sweep without ``resume``
    (or ``join``), chunk files without ``sweep.json`` and a folder of an older :data:`FORMAT`.
    ``join=True`` (a shard): create ``sweep.json`` if this process is the first, else verify it.
    """

    def __init__(self, out: str | None, config_sha256: str, *, resume: bool, writer: bool = True):
        self.out = out
        self.config_sha256 = config_sha256
        self.resume = bool(resume) and out is not None
        self.writer = bool(writer) and out is not None
        self.chunk_dir = None if out is None else os.path.join(out, "chunks")
        self.reused = 0
        self.recomputed: list[dict[str, str]] = []

    @classmethod
    def open(cls, out: str | None, config: dict, config_sha256: str, *, resume: bool,
             writer: bool = True, join: bool = False) -> SweepStore:
        store = cls(out, config_sha256, resume=resume or join, writer=writer)
        if out is not None:
            store._check_folder(config, resume, join)
        return store

    def _check_folder(self, config: dict, resume: bool, join: bool) -> None:
        out = self.out
        if os.path.exists(out) and not os.path.isdir(out):
            raise ConfigError(f"--out {out} is a file, not a folder")
        cfg_path = os.path.join(out, CONFIG_FILE)
        if not os.path.exists(cfg_path) and self._create_config(cfg_path, config, resume and not join):
            return
        old = read_config(cfg_path, "--shard" if join else "--resume", wait_s=10.0 if join else 0.0)
        option = "--shard" if join else "--resume"
        if not (resume or join):
            raise ConfigError(f"{out} already holds a sweep; pass --resume to continue it or "
                              f"choose another --out")
        if old.get("format") != FORMAT:
            raise ConfigError(
                f"{option}: {cfg_path} is format {old.get('format')!r}, this smcjax writes {FORMAT!r} "
                f"(chunks sized from the work, checksummed chunk files); its chunks cannot be reused "
                f"- run the sweep again into a new --out")
        diff = config_differences(old, config)
        if diff:
            raise ConfigError(f"{option}: {out} holds a different sweep (differs in: {', '.join(diff)})")
        if self.writer:
            os.makedirs(self.chunk_dir, exist_ok=True)

    def _create_config(self, cfg_path: str, config: dict, warn_new: bool) -> bool:
        """Create ``sweep.json`` (True), or find that another process just did (False: verify it)."""
        chunks = sorted(glob.glob(os.path.join(self.chunk_dir, "chunk_*.npz")))
        if chunks and os.path.exists(cfg_path):  # created, and chunks written, since our first look
            return False
        if chunks:
            raise ConfigError(
                f"{self.out}: {len(chunks)} chunk file(s) in {self.chunk_dir} but no {CONFIG_FILE}, so "
                f"which sweep they belong to (seed, spreads, gains, ...) is unknown; restore "
                f"{cfg_path}, or delete {self.chunk_dir} to start over, or choose another --out")
        if warn_new:
            warnings.warn(f"--resume: {self.out} holds no sweep yet; starting a new one", RuntimeWarning,
                          stacklevel=5)
        if not self.writer:
            return True
        try:
            os.makedirs(self.out, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"--out {self.out}: cannot create the folder ({err})") from None
        if not create_json_exclusive(cfg_path, config):
            return False
        os.makedirs(self.chunk_dir, exist_ok=True)
        return True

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

    def verify_trajectories(self, indices: np.ndarray, ts: np.ndarray) -> tuple[dict | None, str | None]:
        """``trajectories.npz`` checked like a chunk (and its save times): ``(data, None)`` or ``(None, why)``."""
        path = self.trajectories_path()
        if not os.path.exists(path):
            return None, "missing"
        data, why = read_checked(path, self.config_sha256, TRAJECTORY_INDEX, indices, ("draw_index", "ts", "e", "u"))
        if data is not None and not np.array_equal(data["ts"], ts):
            return None, "its save times are not this sweep's"
        return data, why

    def save_trajectories(self, data: Mapping[str, np.ndarray]) -> None:
        if self.out is not None:
            self._save(self.trajectories_path(), TRAJECTORY_INDEX, data)

    def verify_chunks(self, n_chunks: int, indices, keys) -> tuple[list[dict | None], list[tuple[int, str]]]:
        """Every chunk file checked (hash, index, checksum, draws): ``(arrays or None, [(c, why), ...])``.

        ``indices(c)``: the draw indices of chunk c.  Nothing is recomputed or rewritten.
        """
        chunks, problems = [], []
        for c in range(n_chunks):
            path = self.chunk_path(c)
            data, why = (read_checked(path, self.config_sha256, c, indices(c), keys) if os.path.exists(path)
                         else (None, "missing"))
            chunks.append(data)
            if why is not None:
                problems.append((c, why))
        return chunks, problems

    def shard_record_path(self, shard: tuple[int, int]) -> str:
        return os.path.join(self.out, SHARD_DIR, f"shard_{shard[0]}_of_{shard[1]}.json")

    def save_shard_record(self, shard: tuple[int, int], record: dict) -> None:
        """``shards/shard_K_of_N.json``: what shard K of N computed, and its timing."""
        if self.writer:
            write_json(self.shard_record_path(shard), record)

    def shard_records(self) -> list[dict]:
        """The shard records of this sweep, by file name."""
        out = []
        for path in sorted(glob.glob(os.path.join(self.out, SHARD_DIR, "shard_*_of_*.json"))):
            try:
                with open(path) as f:
                    rec = json.load(f)
                if not isinstance(rec, dict):
                    raise ValueError(f"a JSON {type(rec).__name__}, not an object")
            except (OSError, ValueError) as err:  # truncated, not JSON, unreadable
                raise ConfigError(f"merge: cannot read the shard record {path} ({err}); run that shard again "
                                  f"(smcjax sweep ... --shard K/N rewrites it) or delete the file") from None
            if rec.get("config_sha256") == self.config_sha256:
                out.append(rec)
        return out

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


__all__ = ["CHECK_KEYS", "CONFIG_FILE", "SHARD_DIR", "IncompleteSweepError", "SweepResult", "SweepStore",
           "arrays_sha256", "chunk_ranges", "create_json_exclusive", "load_results", "read_checked",
           "read_config", "save_npz_atomic", "tmp_name"]
