"""HDF5 run files: scene, time series, snapshots, checkpoint and summary of one run.

Layout (``FORMAT_VERSION`` 1)::

    /                          attrs: format = "jaxsusp-run", format_version = 1,
                                      jaxsusp_version, created (ISO 8601, UTC),
                                      scene_toml (Scene.to_toml_string())
    /timeseries/<name>         float64 (n_rows,), resizable, chunked; one dataset per
                               observable, all the same length
    /timeseries                attrs: columns (names, in the order they were defined)
    /snapshots/<index:06d>     group: positions (N, 3), radii (N,), any extra arrays;
                               attrs: strain
    /checkpoint                group: a flat set of named arrays (datasets);
                               attrs: the caller's scalars (strain, step, ...) plus the
                               bookkeeping n_timeseries_rows, next_snapshot, sequence,
                               complete
    /summary                   attrs: name -> mean, name_err -> statistical error

Checkpoints are written atomically at the level of HDF5 objects: the new one is
written in full to ``/checkpoint_new`` and marked ``complete`` (its last attr),
the file is flushed, then ``/checkpoint`` is renamed ``/checkpoint_old``,
``/checkpoint_new`` renamed ``/checkpoint``, the old one deleted, and the file
flushed again. Renames are link operations: whatever point a failure stops at,
some complete checkpoint is left; reading picks the complete one with the
highest ``sequence``. What this cannot protect against is HDF5 itself: a kill
while the library is writing its own metadata can leave the file unreadable
(HDF5 has no journal), so keep the run's previous files if they matter. HDF5 does not reclaim the space of deleted
objects after the file is closed, so a file grows by one checkpoint per resumed
session at most (``h5repack`` compacts it).

Resume (:func:`open_for_resume`) re-opens the file, recovers the checkpoint,
and truncates every time series to the ``n_timeseries_rows`` the checkpoint
recorded and deletes snapshots with index >= ``next_snapshot``, so that a
resumed run writes exactly what an uninterrupted one would have.

Time-series rows are floats (ints and bools are stored as float64); the
observables are whatever the caller defines, fixed at creation or by the
first row.

One writer at a time: :class:`RunLock` is an exclusive ``fcntl.flock`` on the
sidecar file ``RUN.h5.lock`` (next to ``RUN.h5``; left in place, it holds no
data). :func:`jaxsusp.runner.run` takes it before it opens anything for
writing and holds it for the whole run; a second writer (new run, overwrite or
resume) is refused with :class:`RunFileBusyError`. The kernel drops the lock
when its process dies (also on SIGKILL), so a killed run never leaves a stale
lock. Readers (:meth:`RunFile.open` with "r") do not take it.
"""
from __future__ import annotations

import dataclasses
import datetime
import errno
import fcntl
import math
import os
from importlib import metadata
from typing import Any, Callable, Mapping, NamedTuple

import h5py
import numpy as np

from jaxsusp.scene import Scene

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "Checkpoint",
    "Resume",
    "RunFile",
    "RunFileBusyError",
    "RunLock",
    "create_run",
    "lock_path",
    "scene_differences",
    "open_for_resume",
]

FORMAT = "jaxsusp-run"
FORMAT_VERSION = 1

_CHECKPOINT = "checkpoint"
_CHECKPOINT_NEW = "checkpoint_new"
_CHECKPOINT_OLD = "checkpoint_old"
_BOOKKEEPING = ("n_timeseries_rows", "next_snapshot", "sequence", "complete")
_CHUNK = 1024


class Checkpoint(NamedTuple):
    """A checkpoint: ``arrays`` (name -> np.ndarray) and ``attrs`` (name -> scalar).

    ``attrs`` holds the caller's scalars and the bookkeeping entries
    n_timeseries_rows, next_snapshot, sequence and complete.
    """

    arrays: dict[str, np.ndarray]
    attrs: dict[str, Any]


class Resume(NamedTuple):
    """What :func:`open_for_resume` returns.

    run: the open :class:`RunFile` (read-write), truncated to the checkpoint.
    scene: the run's :class:`jaxsusp.scene.Scene`.
    checkpoint: the last complete :class:`Checkpoint`, or None (restart from scratch).
    n_rows: time-series rows kept (those written up to the checkpoint).
    """

    run: "RunFile"
    scene: Scene
    checkpoint: Checkpoint | None
    n_rows: int


class RunFileBusyError(RuntimeError):
    """Another process holds the write lock of a run file (it is writing it)."""


def lock_path(path) -> str:
    """The sidecar lock file of run file ``path``: ``path + ".lock"``."""
    return os.fspath(path) + ".lock"


class RunLock:
    """Exclusive write lock of one run file (``fcntl.flock`` on ``RUN.h5.lock``).

    Non-blocking: if another process holds it, :class:`RunFileBusyError` is
    raised at once, naming the file and the holder's pid (written into the lock
    file by the holder). Release with :meth:`release` or use as a context
    manager. flock locks belong to an open file description, so a second
    RunLock of the same file in the same process is refused as well.
    """

    def __init__(self, path):
        self.path = os.fspath(path)
        self.lock_file = lock_path(self.path)
        try:
            fd = os.open(self.lock_file, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise OSError(err.errno, f"cannot create the lock file {self.lock_file} of run file "
                          f"{self.path}: {err.strerror}") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            holder = ""
            try:
                text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
                holder = f" (pid {text})" if text.isdigit() else ""
            except OSError:
                pass
            os.close(fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunFileBusyError(f"run file {self.path} is being written by another process{holder} "
                                       f"(lock {self.lock_file} is held); wait for it to finish, or write "
                                       "to another --out") from None
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode("ascii"), 0)
        self._fd = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self):
        if self._fd is not None:
            fd, self._fd = self._fd, None
            try:
                os.ftruncate(fd, 0)
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    def __del__(self):
        try:
            self.release()
        except Exception:
            pass


def scene_differences(stored: Scene, given: Scene, *, ignore=("strain",)) -> list[str]:
    """Human-readable differences ``"name: A in the file, B given"`` between two scenes
    (their inputs, :meth:`Scene.to_dict`, ``ignore`` left out; derived sizes follow
    the inputs and are not listed); empty if they are equal."""
    a, b = stored.to_dict(), given.to_dict()
    out = []
    for name in dict.fromkeys(list(a) + list(b)):
        if name in ignore:
            continue
        va, vb = a.get(name, "unset"), b.get(name, "unset")
        if va != vb:
            out.append(f"{name}: {va!r} in the file, {vb!r} given")
    if not out and stored.replace(strain=given.strain) != given:
        for field in dataclasses.fields(Scene):
            if field.name not in ignore and getattr(stored, field.name) != getattr(given, field.name):
                out.append(f"{field.name}: {getattr(stored, field.name)!r} in the file, "
                           f"{getattr(given, field.name)!r} given")
    return out


def _package_version() -> str:
    try:
        return metadata.version("jaxsusp")
    except metadata.PackageNotFoundError:
        return "unknown"


def _check_name(kind: str, name) -> str:
    if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
        raise ValueError(f"{kind} name {name!r} must be a non-empty string without '/'")
    return name


def _as_array(kind: str, name: str, value) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except TypeError as err:  # e.g. a typed jax PRNG key array
        raise ValueError(f"{kind} {name!r}: cannot convert to a numpy array ({err}); "
                         "for jax PRNG keys store jax.random.key_data(key)") from err
    if arr.dtype == object or arr.dtype.kind in "OUSV":
        raise ValueError(f"{kind} {name!r}: only numeric or boolean arrays can be stored, "
                         f"got dtype {arr.dtype}")
    return arr


def _as_scalar_attr(kind: str, name: str, value):
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    arr = np.asarray(value)
    if arr.shape == () and arr.dtype.kind in "biuf":
        return arr.item()
    raise ValueError(f"{kind} attr {name!r} must be a scalar (bool, int, float or str), "
                     f"got {value!r}")


def _py(value):
    """HDF5 attr value -> Python scalar (numpy scalars unwrapped)."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


class RunFile:
    """An open run file. Build with :meth:`create`, :meth:`open` or :func:`open_for_resume`.

    Usable as a context manager (closes the file on exit).
    """

    def __init__(self, h5: h5py.File):
        if h5.attrs.get("format") != FORMAT:
            path = h5.filename
            h5.close()
            raise ValueError(f"{path} is not a jaxsusp run file (attr format != {FORMAT!r})")
        version = int(h5.attrs.get("format_version", -1))
        if version != FORMAT_VERSION:
            path = h5.filename
            h5.close()
            raise ValueError(f"{path}: run-file format version {version} is not supported "
                             f"(this jaxsusp writes {FORMAT_VERSION})")
        self._h5 = h5

    # ------------------------------------------------------------ open/close
    @classmethod
    def create(cls, path, scene: Scene, *, overwrite: bool = False,
               columns=None) -> "RunFile":
        """Create a new run file for ``scene``.

        Args:
          path: file path.
          scene: the run's Scene (stored as TOML text).
          overwrite: replace an existing file; otherwise an existing file is an error.
          columns: optional names of the time-series observables; if None, the first
            :meth:`append_row` defines them.
        Raises:
          FileExistsError: the file exists and overwrite is False.
        """
        if not isinstance(scene, Scene):
            raise ValueError(f"RunFile.create: scene must be a Scene, got {type(scene).__name__}")
        path = os.fspath(path)
        if os.path.exists(path) and not overwrite:
            raise FileExistsError(f"run file {path} already exists; pass overwrite=True to "
                                  "replace it, or resume it with open_for_resume")
        h5 = h5py.File(path, "w")
        h5.attrs["format"] = FORMAT
        h5.attrs["format_version"] = FORMAT_VERSION
        h5.attrs["jaxsusp_version"] = _package_version()
        h5.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        h5.attrs["scene_toml"] = scene.to_toml_string()
        h5.create_group("timeseries").attrs["columns"] = np.array([], dtype=h5py.string_dtype())
        h5.create_group("snapshots")
        h5.create_group("summary")
        run = cls(h5)
        if columns is not None:
            run._define_columns(columns)
        h5.flush()
        return run

    @classmethod
    def open(cls, path, mode: str = "r") -> "RunFile":
        """Open an existing run file, ``mode`` "r" (read) or "r+" (read-write)."""
        if mode not in ("r", "r+"):
            raise ValueError(f"RunFile.open: mode must be 'r' or 'r+', got {mode!r}")
        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"run file {path} does not exist")
        return cls(h5py.File(path, mode))

    def close(self):
        if self._h5.id.valid:
            self._h5.close()

    def flush(self):
        self._h5.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def path(self) -> str:
        return self._h5.filename

    @property
    def h5(self) -> h5py.File:
        """The underlying h5py.File (for inspection; prefer the methods to write)."""
        return self._h5

    @property
    def scene(self) -> Scene:
        return Scene.from_stored_toml_string(_py(self._h5.attrs["scene_toml"]))

    @property
    def jaxsusp_version(self) -> str:
        return _py(self._h5.attrs["jaxsusp_version"])

    @property
    def created(self) -> str:
        return _py(self._h5.attrs["created"])

    # ----------------------------------------------------------- time series
    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(_py(c) for c in self._h5["timeseries"].attrs["columns"])

    @property
    def n_rows(self) -> int:
        cols = self.columns
        return int(self._h5["timeseries"][cols[0]].shape[0]) if cols else 0

    def _define_columns(self, columns):
        columns = [_check_name("time-series column", c) for c in columns]
        if not columns:
            raise ValueError("time series needs at least one column")
        if len(set(columns)) != len(columns):
            raise ValueError(f"duplicate time-series columns in {columns}")
        group = self._h5["timeseries"]
        if self.columns:
            raise ValueError(f"time-series columns are already defined: {list(self.columns)}")
        for name in columns:
            group.create_dataset(name, shape=(0,), maxshape=(None,), chunks=(_CHUNK,),
                                 dtype=np.float64)
        group.attrs["columns"] = np.array(columns, dtype=h5py.string_dtype())

    def _check_row_keys(self, keys):
        if not self.columns:
            self._define_columns(list(keys))
        expected = set(self.columns)
        if set(keys) != expected:
            missing = sorted(expected - set(keys))
            extra = sorted(set(keys) - expected)
            raise ValueError(f"time-series row does not match the columns {list(self.columns)}: "
                             f"missing {missing}, unknown {extra}")

    def append_row(self, row: Mapping[str, float]):
        """Append one row (name -> scalar) to /timeseries."""
        self.append_rows({k: [v] for k, v in row.items()})

    def append_rows(self, rows: Mapping[str, Any]):
        """Append several rows at once: name -> 1-D array, all of one length."""
        self._check_row_keys(rows.keys())
        values = {}
        for name in self.columns:
            arr = _as_array("time-series column", name, rows[name]).astype(np.float64)
            if arr.ndim != 1:
                raise ValueError(f"time-series column {name!r}: expected scalars, got shape "
                                 f"{arr.shape[1:]} per row")
            values[name] = arr
        lengths = {arr.shape[0] for arr in values.values()}
        if len(lengths) != 1:
            raise ValueError(f"time-series columns have different lengths {sorted(lengths)}")
        (m,) = lengths
        n = self.n_rows
        group = self._h5["timeseries"]
        for name, arr in values.items():
            ds = group[name]
            ds.resize((n + m,))
            ds[n:] = arr

    def read_timeseries(self) -> dict[str, np.ndarray]:
        """All time series, name -> (n_rows,) float64."""
        group = self._h5["timeseries"]
        return {name: group[name][()] for name in self.columns}

    def _truncate_timeseries(self, n_rows: int):
        group = self._h5["timeseries"]
        for name in self.columns:
            if group[name].shape[0] > n_rows:
                group[name].resize((n_rows,))

    # -------------------------------------------------------------- snapshots
    def snapshot_indices(self) -> list[int]:
        return sorted(int(k) for k in self._h5["snapshots"].keys())

    def write_snapshot(self, positions, radii, strain: float, *, index: int | None = None,
                       **extra) -> int:
        """Write /snapshots/<index>: positions (N, 3), radii (N,), strain, extra arrays.

        index None = one after the largest existing. Returns the index used.
        """
        positions = _as_array("snapshot array", "positions", positions)
        radii = _as_array("snapshot array", "radii", radii)
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise ValueError(f"snapshot positions must have shape (N, 3), got {positions.shape}")
        if radii.shape != (positions.shape[0],):
            raise ValueError(f"snapshot radii must have shape ({positions.shape[0]},), "
                             f"got {radii.shape}")
        strain = float(strain)
        if not math.isfinite(strain):
            raise ValueError(f"snapshot strain must be finite, got {strain}")
        existing = self.snapshot_indices()
        if index is None:
            index = existing[-1] + 1 if existing else 0
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < 10**6:
            raise ValueError(f"snapshot index {index!r} must be an integer in [0, 10^6)")
        index = int(index)
        key = f"{index:06d}"
        if key in self._h5["snapshots"]:
            raise ValueError(f"snapshot {key} already exists")
        arrays = {"positions": positions, "radii": radii}
        for name, value in extra.items():
            arrays[_check_name("snapshot array", name)] = _as_array("snapshot array", name, value)
        group = self._h5["snapshots"].create_group(key)
        for name, arr in arrays.items():
            group.create_dataset(name, data=arr)
        group.attrs["strain"] = strain
        return index

    def read_snapshot(self, index: int) -> dict[str, Any]:
        """Snapshot ``index`` as a dict: its arrays and 'strain'."""
        key = f"{int(index):06d}"
        if key not in self._h5["snapshots"]:
            raise KeyError(f"no snapshot {key} in {self.path}; have {self.snapshot_indices()}")
        group = self._h5["snapshots"][key]
        out = {name: group[name][()] for name in group.keys()}
        out["strain"] = float(group.attrs["strain"])
        return out

    def _delete_snapshots_from(self, first: int):
        for index in self.snapshot_indices():
            if index >= first:
                del self._h5["snapshots"][f"{index:06d}"]

    # ------------------------------------------------------------- checkpoint
    def write_checkpoint(self, arrays: Mapping[str, Any], attrs: Mapping[str, Any] | None = None,
                         *, hook: Callable[[str], None] | None = None):
        """Write the checkpoint atomically (see the module docstring) and flush.

        Args:
          arrays: flat mapping name -> array (state, neighbour data, RNG key data...).
          attrs: scalar attributes (e.g. strain, step); names in
            ("n_timeseries_rows", "next_snapshot", "sequence", "complete") are reserved
            and set here: rows and snapshots written so far belong to the checkpoint.
          hook: called with each array name right after it is written (progress
            reporting; tests use it to fail mid-write).
        """
        attrs = dict(attrs or {})
        reserved = sorted(set(attrs) & set(_BOOKKEEPING))
        if reserved:
            raise ValueError(f"checkpoint attrs {reserved} are reserved (set by write_checkpoint)")
        prepared = {_check_name("checkpoint array", k): _as_array("checkpoint array", k, v)
                    for k, v in arrays.items()}
        scalars = {_check_name("checkpoint attr", k): _as_scalar_attr("checkpoint", k, v)
                   for k, v in attrs.items()}
        previous = self._latest_checkpoint_group()
        sequence = int(previous.attrs["sequence"]) + 1 if previous is not None else 0
        snapshots = self.snapshot_indices()

        h5 = self._h5
        if _CHECKPOINT_NEW in h5:  # debris of an interrupted write
            del h5[_CHECKPOINT_NEW]
        try:
            group = h5.create_group(_CHECKPOINT_NEW)
            for name, arr in prepared.items():
                group.create_dataset(name, data=arr)
                if hook is not None:
                    hook(name)
            for name, value in scalars.items():
                group.attrs[name] = value
            group.attrs["n_timeseries_rows"] = self.n_rows
            group.attrs["next_snapshot"] = snapshots[-1] + 1 if snapshots else 0
            group.attrs["sequence"] = sequence
            group.attrs["complete"] = True  # last: marks the group as whole
        except BaseException:
            if _CHECKPOINT_NEW in h5:
                del h5[_CHECKPOINT_NEW]
            raise
        h5.flush()
        if _CHECKPOINT_OLD in h5:
            del h5[_CHECKPOINT_OLD]
        if _CHECKPOINT in h5:
            h5.move(_CHECKPOINT, _CHECKPOINT_OLD)
        h5.move(_CHECKPOINT_NEW, _CHECKPOINT)
        if _CHECKPOINT_OLD in h5:
            del h5[_CHECKPOINT_OLD]
        h5.flush()

    def _latest_checkpoint_group(self):
        best = None
        for key in (_CHECKPOINT, _CHECKPOINT_NEW, _CHECKPOINT_OLD):
            if key in self._h5:
                group = self._h5[key]
                if bool(group.attrs.get("complete", False)) and (
                        best is None or int(group.attrs["sequence"]) > int(best.attrs["sequence"])):
                    best = group
        return best

    def read_checkpoint(self) -> Checkpoint | None:
        """The newest complete checkpoint, or None if there is none."""
        group = self._latest_checkpoint_group()
        if group is None:
            return None
        arrays = {name: group[name][()] for name in group.keys()}
        attrs = {name: _py(value) for name, value in group.attrs.items()}
        return Checkpoint(arrays, attrs)

    def _settle_checkpoint(self):
        """Make the newest complete checkpoint /checkpoint and drop the others (r+ only)."""
        best = self._latest_checkpoint_group()
        h5 = self._h5
        if best is not None and best.name != "/" + _CHECKPOINT:
            if _CHECKPOINT in h5:
                del h5[_CHECKPOINT]
            h5.move(best.name, _CHECKPOINT)
        for key in (_CHECKPOINT_NEW, _CHECKPOINT_OLD):
            if key in h5:
                del h5[key]
        if best is None and _CHECKPOINT in h5:  # incomplete leftover
            del h5[_CHECKPOINT]

    # ---------------------------------------------------------------- summary
    def write_summary(self, values: Mapping[str, Any]):
        """Write /summary attrs; each value is a float (mean), a (mean, error) pair, or an
        object with ``mean`` and ``stderr`` (e.g. :class:`jaxsusp.stats.BlockAverage`).

        The error goes to ``<name>_err``. Existing entries of other names are kept.
        """
        group = self._h5["summary"]
        for name, value in values.items():
            _check_name("summary", name)
            if hasattr(value, "mean") and hasattr(value, "stderr"):
                mean, err = value.mean, value.stderr
            elif isinstance(value, (tuple, list)) and len(value) == 2:
                mean, err = value
            else:
                mean, err = value, None
            group.attrs[name] = float(mean)
            if err is not None:
                group.attrs[name + "_err"] = float(err)
        self._h5.flush()

    def read_summary(self) -> dict[str, float]:
        """All /summary attrs (name -> mean, name_err -> error)."""
        return {k: _py(v) for k, v in self._h5["summary"].attrs.items()}


def create_run(path, scene: Scene, *, overwrite: bool = False, columns=None) -> RunFile:
    """Create a run file; see :meth:`RunFile.create`."""
    return RunFile.create(path, scene, overwrite=overwrite, columns=columns)


def open_for_resume(path) -> Resume:
    """Re-open a run file to continue it from its last complete checkpoint.

    Time-series rows and snapshots written after that checkpoint are removed, so that
    the resumed run reproduces an uninterrupted one. Without any complete checkpoint
    the run restarts from scratch: all rows and snapshots are removed and
    ``checkpoint`` is None.
    """
    run = RunFile.open(path, "r+")
    try:
        run._settle_checkpoint()
        checkpoint = run.read_checkpoint()
        if checkpoint is None:
            n_rows, next_snapshot = 0, 0
        else:
            n_rows = int(checkpoint.attrs["n_timeseries_rows"])
            next_snapshot = int(checkpoint.attrs["next_snapshot"])
        if run.n_rows < n_rows:
            raise ValueError(f"{run.path}: the checkpoint records {n_rows} time-series rows but "
                             f"only {run.n_rows} exist: the file is inconsistent")
        run._truncate_timeseries(n_rows)
        run._delete_snapshots_from(next_snapshot)
        run.flush()
        scene = run.scene
    except BaseException:
        run.close()
        raise
    return Resume(run, scene, checkpoint, n_rows)
