"""Score a grasp database in chunks, resumably, into an HDF5 results file (or a CSV).

The results file is created whole before the first chunk (every dataset allocated, filled
with NaN / -1) and flushed; each chunk's rows are then written and flushed, and only after
that is the chunk's flag in ``committed`` set and flushed. A run killed at any moment leaves a
readable file whose committed chunks are complete; ``resume=True`` scores only the chunks
not committed. A CSV output is written at the end, atomically (temporary file + rename),
from its checkpoint ``<out>.ckpt.h5``, which is then removed; so is a ``.parquet`` output
(needs pyarrow).

Several processes (``jax.distributed``, :func:`score_distributed`) each score a contiguous
block of the chunks (:func:`jaxgrasp.process_shard` of the chunks) into their own part file
``<out>.part-<I>-of-<N>.h5`` of the same layout, resumable the same way; :func:`merge` joins
the complete parts into ``out``. The chunks are those of one process scoring everything, so
every grasp is scored in the same batch as there, and the merged file holds the same rows and
values as a single-process run of the same options.
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import json
import pathlib
import re
import time

import numpy as np

from jaxgrasp._distributed import process_shard
from jaxgrasp._io import atomic_path
from jaxgrasp._params import DEFAULTS
from jaxgrasp.quality import METHODS as PGR_METHODS

METHODS = ("pcr",) + PGR_METHODS
_PARAMS = ("mu", "fmin", "fmax")
RESULT_FIELDS = ("value", "status", "states", "n_configurations", "n_solved")
_SUFFIXES = (".h5", ".hdf5", ".csv", ".parquet")
_FORMAT = "jaxgrasp-results"
_PART_NAME = re.compile(r"\.part-(\d+)-of-(\d+)\.h5")


class ResumeError(ValueError):
    """An existing results file does not belong to this run (``reason`` says why; the
    remedy is to overwrite it)."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(f"{reason}; pass overwrite=True to score it again")


class OutputExistsError(FileExistsError):
    """``out`` exists and neither resume nor overwrite was asked for."""

    def __init__(self, path):
        self.path = pathlib.Path(path)
        super().__init__(f"out: {path} exists; pass resume=True to continue it or "
                         "overwrite=True to replace it")


class NotResultsError(ValueError):
    """A file that is not a results file of :func:`score`."""


class ScoreInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) stopped :func:`score` at a chunk boundary; ``summary`` says what is
    committed (every committed chunk is complete: resume to score the rest)."""

    def __init__(self, summary: dict, out):
        self.summary = summary
        self.out = pathlib.Path(out)
        super().__init__(f"interrupted: {summary['scored_rows']} of {summary['grasps']} "
                         f"grasps committed to {out}")


class MergeError(ValueError):
    """Part files that cannot be merged: missing, incomplete or of another run."""


def _run_key(db_path, n, nc, method, h, convention, chunk, params, lam):
    return json.dumps(dict(db=str(pathlib.Path(db_path).resolve()), n=n, nc=nc, method=method,
                           h=h if method == "h2" else None, convention=convention, chunk=chunk,
                           params=params, lam=bool(lam)), sort_keys=True)


def _layout(f, key, n, nc, n_chunks, lam, object_id):
    """Fill an open, empty HDF5 file with the datasets of n unscored rows."""
    import h5py

    f.attrs["format"] = _FORMAT
    f.attrs["run"] = key
    f.create_dataset("value", data=np.full(n, np.nan))
    f.create_dataset("status", data=np.full(n, -1, np.int32))
    f.create_dataset("states", data=np.zeros((n, nc), np.int8))
    f.create_dataset("n_configurations", data=np.zeros(n, np.int64))
    f.create_dataset("n_solved", data=np.zeros(n, np.int64))
    if lam:
        f.create_dataset("lam", data=np.full((n, 3 * nc), np.nan))
    if object_id is not None:
        f.create_dataset("object_id", data=np.asarray(object_id).astype(object),
                         dtype=h5py.string_dtype())
    f.create_dataset("committed", data=np.zeros(n_chunks, bool))
    f.create_dataset("seconds", data=np.zeros(n_chunks))


def _create(path, key, n, nc, n_chunks, lam, object_id, part=None):
    import h5py

    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        _layout(f, key, n, nc, n_chunks, lam, object_id)
        if part is not None:
            f.attrs["part"] = json.dumps(part, sort_keys=True)


def _part_attr(f):
    return json.loads(f.attrs["part"]) if "part" in f.attrs else None


def part_path(out, process_index: int, process_count: int) -> pathlib.Path:
    """The part file that process ``process_index`` of ``process_count`` writes for ``out``.

    Example:
      >>> from jaxgrasp import scoring
      >>> scoring.part_path("res.csv", 1, 4).name
      'res.csv.part-1-of-4.h5'
    """
    out = pathlib.Path(out)
    return out.with_name(f"{out.name}.part-{int(process_index)}-of-{int(process_count)}.h5")


def read_results(path) -> dict:
    """The rows of the committed chunks of a results file (``.h5``, also of a killed run, or
    a part file of one process) or of a finished CSV / Parquet file, as a dict of arrays
    (``index``: the database rows)."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    if path.suffix not in _SUFFIXES:
        raise NotResultsError(f"{path}: not a results file of `jaxgrasp score` (expected "
                              f"{', '.join(_SUFFIXES)})")
    need = ("index", "value", "status", "states", "n_configurations", "n_solved")
    if path.suffix == ".parquet":
        try:
            table = _pyarrow().parquet.read_table(path).to_pydict()
        except Exception as err:  # noqa: BLE001 - pyarrow's many error types
            raise NotResultsError(f"{path}: not a readable Parquet file ({err})") from None
        _require_columns(path, table, need)
        out = {k: np.asarray(v) for k, v in table.items()}
        out["states"] = list(table["states"])
        return out
    if path.suffix == ".csv":
        import csv

        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            _require_columns(path, reader.fieldnames or [], need)
            rows = list(reader)
        out = {"index": np.array([int(r["index"]) for r in rows], np.int64),
               "value": np.array([float(r["value"]) for r in rows]),
               "status": np.array([int(r["status"]) for r in rows], np.int32),
               "states": [r["states"] for r in rows],
               "n_configurations": np.array([int(r["n_configurations"]) for r in rows]),
               "n_solved": np.array([int(r["n_solved"]) for r in rows])}
        if rows and "object_id" in rows[0]:
            out["object_id"] = np.array([r["object_id"] for r in rows])
        return out
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError:
        raise NotResultsError(f"{path}: not a results file of `jaxgrasp score` (not an "
                              "HDF5 file)") from None
    with f:
        if f.attrs.get("format") != _FORMAT:
            missing = [k for k in ("committed",) + RESULT_FIELDS if k not in f]
            raise NotResultsError(f"{path}: not a results file of `jaxgrasp score` ("
                                  + (f"no dataset {missing[0]!r}" if missing else
                                     f"no attribute format = {_FORMAT!r}") + ")")
        committed = f["committed"][()]
        chunk = json.loads(f.attrs["run"])["chunk"]
        part = _part_attr(f)
        n = f["value"].shape[0]
        done = np.zeros(n, bool)
        for c in np.flatnonzero(committed):
            done[c * chunk:(c + 1) * chunk] = True
        out = {"index": np.flatnonzero(done) + (part["start"] if part else 0)}
        for name in RESULT_FIELDS + ("lam", "object_id"):
            if name in f:
                v = f[name][()][done]
                if name == "object_id":
                    v = np.array([x.decode() if isinstance(x, bytes) else str(x) for x in v])
                out[name] = v
        out["run"] = json.loads(f.attrs["run"])
        if part:
            out["part"] = part
        out["seconds"] = f["seconds"][()][committed]
    return out


def _require_columns(path, have, need):
    missing = [k for k in need if k not in have]
    if missing:
        raise NotResultsError(f"{path}: not a results file of `jaxgrasp score` (no column "
                              f"{missing[0]!r})")


def _pyarrow():
    try:
        import pyarrow
        import pyarrow.parquet  # noqa: F401
    except ImportError as err:
        raise ImportError("a .parquet output needs pyarrow: pip install pyarrow (or the "
                          "'parquet' extra of jaxgrasp)") from err
    return pyarrow


def _status_name(code) -> str:
    from jaxgrasp._result import Status

    return Status(int(code)).name


def _states_text(row) -> str:
    """The states of a grasp's real contacts as digits (a padded contact is 0 in the HDF5
    results and has no digit here)."""
    return "".join(str(int(s)) for s in row if s != 0)


def _write_parquet(ckpt, out):
    pa = _pyarrow()
    res = read_results(ckpt)
    cols = {"index": res["index"], "value": res["value"], "status": res["status"],
            "status_name": [_status_name(s) for s in res["status"]],
            "states": [_states_text(row) for row in res["states"]],
            "n_configurations": res["n_configurations"], "n_solved": res["n_solved"]}
    if "object_id" in res:
        cols["object_id"] = list(res["object_id"])
    with atomic_path(out) as tmp:
        pa.parquet.write_table(pa.table(cols), tmp)


def _write_csv(ckpt, out):
    import csv

    res = read_results(ckpt)
    with atomic_path(out) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        cols = ["index", "value", "status", "status_name", "states", "n_configurations",
                "n_solved"]
        has_id = "object_id" in res
        w.writerow(cols + (["object_id"] if has_id else []))
        for j, i in enumerate(res["index"]):
            row = [int(i), repr(float(res["value"][j])), int(res["status"][j]),
                   _status_name(res["status"][j]), _states_text(res["states"][j]),
                   int(res["n_configurations"][j]), int(res["n_solved"][j])]
            w.writerow(row + ([res["object_id"][j]] if has_id else []))


def _check_output(out, method, chunk) -> pathlib.Path:
    """Check the options that need no database; returns ``out`` as a path."""
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk: expected a positive integer, got {chunk!r}")
    out = pathlib.Path(out)
    if out.suffix not in _SUFFIXES:
        raise ValueError(f"out: expected a .h5, .csv or .parquet path, got {out}")
    if out.suffix == ".parquet":
        _pyarrow()  # fail before any work
    return out


def _is_table(out) -> bool:
    """A CSV / Parquet output is written whole at the end from an HDF5 checkpoint."""
    return pathlib.Path(out).suffix in (".csv", ".parquet")


def _checkpoint(out) -> pathlib.Path:
    return out.with_name(out.name + ".ckpt.h5") if _is_table(out) else out


def checkpoint_path(out) -> pathlib.Path:
    """The HDF5 file a run into ``out`` commits its chunks to (``out`` itself, or the
    checkpoint of a CSV / Parquet output)."""
    return _checkpoint(pathlib.Path(out))


def check_params(params: dict, where: str | None = None) -> None:
    """Refuse impossible mu / fmin / fmax / k (scalars, or per-grasp arrays naming the first
    bad row) before anything is written. ``where``: the prefix of a per-grasp message."""
    from jaxgrasp._params import PARAM_RULES

    p = {k: np.asarray(v, np.float64) for k, v in params.items()}
    for name, rule, what in PARAM_RULES:
        ok = rule(p) & np.isfinite(p[name])
        if np.all(ok):
            continue
        if p[name].ndim == 0:
            extra = f" (fmin = {float(p['fmin']):g})" if name == "fmax" else ""
            raise ValueError(f"{name}: expected {what}, got {float(p[name]):g}{extra}")
        i = int(np.flatnonzero(~ok)[0])
        raise ValueError(f"{where} {name!r}, row {i}: expected {what}, got "
                         f"{float(p[name][i]):g}"
                         + (f" (fmin = {float(p['fmin'][i]):g})" if name == "fmax" else "")
                         + f" ({int(np.sum(~ok))} rows bad)")


@dataclasses.dataclass(frozen=True)
class _Job:
    """A database and the options that fix every result of scoring it."""

    db_path: str
    data: object  # jaxgrasp.db.GraspDB
    method: str
    h: int
    convention: str
    chunk: int
    defaults: dict
    lam: bool

    @property
    def n(self) -> int:
        return self.data.n

    @property
    def nc(self) -> int:
        return self.data.nc

    @property
    def n_chunks(self) -> int:
        return -(-self.n // self.chunk)

    @property
    def key(self) -> str:
        return _run_key(self.db_path, self.n, self.nc, self.method, self.h, self.convention,
                        self.chunk, self.defaults, self.lam)


def _job(db_path, method, h, convention, chunk, params, lam) -> _Job:
    import jaxgrasp
    from jaxgrasp import db as dbmod

    data = dbmod.read(db_path)
    if method == "exact" and data.nc > jaxgrasp.EXACT_NC_LIMIT:
        raise ValueError(f"method: exact PGR of nc = {data.nc} padded contacts is too large "
                         "here; use h1 or h2")
    if method == "h2" and not 1 <= h <= data.nc:
        raise ValueError(f"h: expected an integer in [1, nc={data.nc}], got {h}")
    defaults = {**DEFAULTS, **(params or {})}
    check_params(defaults)
    stored = data.params()
    if stored:
        # per-grasp values of the database, where it has them: row by row
        per = {k: np.broadcast_to(stored.get(k, defaults[k]), (data.n,)) for k in defaults}
        check_params(per, where=f"{db_path}: dataset")
    return _Job(str(db_path), data, method, h, convention, int(chunk), defaults, bool(lam))


def _open(path, job, resume, rows, part=None):
    """Check a results file of ``job`` to resume, or create it for database rows ``rows``."""
    import h5py

    if path.exists() and resume:
        with h5py.File(path, "r") as f:
            if f.attrs.get("run") != job.key or _part_attr(f) != part:
                raise ResumeError(f"out: {path} was written by another run (other database, "
                                  "options or number of processes)")
    else:
        object_id = job.data.object_id
        _create(path, job.key, rows.stop - rows.start, job.nc,
                -(-(rows.stop - rows.start) // job.chunk), job.lam,
                None if object_id is None else object_id[rows], part)


@dataclasses.dataclass(frozen=True)
class _Scored:
    """What one call of :func:`_score_chunks` did."""

    chunks: int
    rows: int
    complete: bool
    status: np.ndarray  # (rows of the file,) -1 where not scored yet
    seconds: np.ndarray  # (chunks,) of this call, in order
    interrupted: bool = False  # stopped by Ctrl-C at a chunk boundary


def _score_chunks(path, job, *, start, devices, progress, desc) -> _Scored:
    """Score the uncommitted chunks of results file ``path``, whose rows are the database
    rows ``start, start + 1, ...`` in chunks of ``job.chunk`` (``start`` is a multiple of it
    unless the file has no rows, so the chunks are those of one process scoring everything)."""
    import h5py
    import jax
    import jax.numpy as jnp

    import jaxgrasp

    chunk, data = job.chunk, job.data

    def score_chunk(g, p, m):
        qp = jaxgrasp.QualityParams(**p)
        if job.method == "pcr":
            return jaxgrasp.pcr(g, qp, convention=job.convention, devices=devices,
                                contact_mask=m)
        return jaxgrasp.pgr(g, qp, method=job.method, h=job.h, convention=job.convention,
                            devices=devices, contact_mask=m)

    bar = None
    scored = rows_now = 0
    with h5py.File(path, "r+") as f:
        n = f["value"].shape[0]
        todo = np.flatnonzero(~f["committed"][()])
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n, initial=n - min(n, sum(
                min(chunk, n - c * chunk) for c in todo)), unit="grasp", dynamic_ncols=True,
                desc=desc)
        def dispatch(c):
            """Start chunk c on the devices (JAX returns before the result is computed)."""
            lo, hi = c * chunk, min(n, (c + 1) * chunk)
            # pad with copies of the last row: one compiled program for every chunk
            rows = start + np.arange(lo, lo + chunk).clip(max=hi - 1)
            g = data.grasps(rows)
            stored = data.params(rows)
            p = {k: jnp.asarray(np.broadcast_to(stored.get(k, job.defaults[k]),
                                                (chunk,))[:, None], jnp.float64)
                 for k in ("mu", "fmin", "fmax", "k")}
            mask = data.mask[rows]
            return c, lo, hi, mask, score_chunk(g, p, jnp.asarray(mask))

        def commit(item, t0):
            nonlocal scored, rows_now
            c, lo, hi, mask, r = item
            r = jax.device_get(r)
            m = hi - lo
            f["value"][lo:hi] = r.value[:m]
            f["status"][lo:hi] = r.status[:m]
            f["states"][lo:hi] = np.where(mask[:m], r.states[:m], 0)  # 0: padding
            f["n_configurations"][lo:hi] = r.n_configurations[:m]
            f["n_solved"][lo:hi] = r.n_solved[:m]
            if job.lam:
                f["lam"][lo:hi] = r.lam[:m]
            f["seconds"][c] = time.perf_counter() - t0
            f.flush()
            f["committed"][c] = True  # only after the chunk's rows are on disk
            f.flush()
            scored += 1
            rows_now += m
            if bar is not None:
                bar.update(m)

        # the next chunk is read and started before the previous one is written, so that the
        # host's work overlaps the devices'; chunks are still committed one by one, in order.
        # Ctrl-C (SIGINT) stops after the chunk being committed: the chunk started meanwhile
        # is dropped, the file stays whole, and a second Ctrl-C interrupts at once.
        with _interrupt_at_chunk_boundary() as stop:
            pending = None
            t0 = time.perf_counter()
            for c in todo:
                item = dispatch(c)
                if pending is not None:
                    commit(pending, t0)
                    t0 = time.perf_counter()
                pending = item
                if stop.requested:
                    pending = None
                    break
            if pending is not None:
                commit(pending, t0)
        complete = bool(np.all(f["committed"][()]))
        status = f["status"][()]
        secs = f["seconds"][()][todo[:scored]]
    if bar is not None:
        bar.close()
    return _Scored(scored, rows_now, complete, status, secs, stop.requested)


class _Stop:
    requested = False


@contextlib.contextmanager
def _interrupt_at_chunk_boundary():
    """While the block runs, the first SIGINT only sets ``requested`` (the loop stops at the
    next chunk boundary); the second one raises KeyboardInterrupt as usual. Outside the main
    thread (no signal handlers there) Ctrl-C behaves as usual."""
    import signal
    import threading

    stop = _Stop()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def on_sigint(signum, frame):
        stop.requested = True
        signal.signal(signal.SIGINT, previous)

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield stop
    finally:
        if signal.getsignal(signal.SIGINT) is on_sigint:
            signal.signal(signal.SIGINT, previous)


def _status_counts(status) -> dict:
    from jaxgrasp._result import Status

    status = np.asarray(status)
    return {Status(int(s)).name: int(np.sum(status == s)) for s in np.unique(status) if s >= 0}


def _summary(job, done: _Scored, seconds) -> dict:
    chunk = job.chunk
    return {"grasps": int(done.status.shape[0]), "scored_rows": int(np.sum(done.status >= 0)),
            "chunks_scored": done.chunks, "complete": done.complete, "seconds": seconds,
            # None where undefined: the summary is strict JSON
            "grasps_per_s": done.rows / seconds if done.chunks else None,
            # after the first chunk of this run (which compiles the program)
            "steady_grasps_per_s": (float((done.rows - min(chunk, done.rows))
                                          / done.seconds[1:].sum())
                                    if done.chunks > 1 and done.seconds[1:].sum() > 0
                                    else None),
            "status": _status_counts(done.status)}


def check_output(out, method, chunk, *, resume: bool, overwrite: bool) -> pathlib.Path:
    """Check what of a run's output needs no database, before anything starts: the method,
    the chunk, the suffix, and that an existing ``out`` comes with resume or overwrite."""
    out = _check_output(out, method, chunk)
    if out.exists() and not (resume or overwrite):
        raise OutputExistsError(out)
    return out


def score(db_path, out, *, method: str = "exact", h: int = 3, convention: str = "paper",
          chunk: int = 1024, resume: bool = False, overwrite: bool = False, params=None,
          devices=None, lam: bool = False, progress: bool = True) -> dict:
    """Score every grasp of a database; see the module doc for the output.

    Args:
      db_path: the database (:mod:`jaxgrasp.db` layout). out: ``.h5``, ``.csv`` or
        ``.parquet`` path.
      method: "pcr", "exact", "h1" or "h2". h: attached contacts of H2.
      convention: "paper" or "syngrasp". chunk: grasps per chunk (one compiled program:
        the last chunk is padded with copies).
      resume: continue an interrupted run into ``out`` (same database and options).
      overwrite: replace an existing ``out``.
      params: dict of mu / fmin / fmax / k defaults (per-grasp values of the database win).
      devices: local devices to use (default all). lam: also store the contact forces.
      progress: show a progress bar (grasps/s, ETA) on stderr.

    Returns:
      A summary dict: grasps, rows scored (all runs), chunks scored now, complete, seconds,
      grasps_per_s (this run, compilation included), steady_grasps_per_s (after this run's
      first chunk), status counts.
    """
    out = _check_output(out, method, chunk)
    job = _job(db_path, method, h, convention, chunk, params, lam)
    table = _is_table(out)
    ckpt = _checkpoint(out)
    if out.exists() and not (resume or overwrite):
        raise OutputExistsError(out)
    if table and out.exists() and resume:
        return {"grasps": job.n, "chunks_scored": 0, "seconds": 0.0,
                "grasps_per_s": None, "already_complete": True}
    _open(ckpt, job, resume, slice(0, job.n))
    t_start = time.perf_counter()
    done = _score_chunks(ckpt, job, start=0, devices=devices, progress=progress,
                         desc=f"{method} {pathlib.Path(db_path).name}")
    seconds = time.perf_counter() - t_start
    if table and done.complete:
        (_write_csv if out.suffix == ".csv" else _write_parquet)(ckpt, out)
        ckpt.unlink()
    summary = _summary(job, done, seconds)
    if done.interrupted and not done.complete:
        raise ScoreInterrupted(summary, out)
    return summary


def _finished(out, job) -> bool:
    """Whether ``out`` is the finished output of ``job`` (a table output cannot say whose
    it is; it was only ever written complete)."""
    import h5py

    if _is_table(out):
        return True
    with h5py.File(out, "r") as f:
        return (f.attrs.get("run") == job.key and _part_attr(f) is None
                and bool(np.all(f["committed"][()])))


def score_part(db_path, out, *, process_index: int, process_count: int, method: str = "exact",
               h: int = 3, convention: str = "paper", chunk: int = 1024, resume: bool = False,
               overwrite: bool = False, params=None, devices=None, lam: bool = False,
               progress: bool = True) -> dict:
    """Score one process's block of a database into its part file of ``out``.

    The block is ``process_shard(n_chunks, process_index, process_count)`` of the chunks of
    one process scoring everything; the part file (:func:`part_path`) has the layout of an
    HDF5 output, with an attribute ``part`` (JSON: index, count, and the database rows
    start, stop). Needs no ``jax.distributed``: the processes do not communicate.

    Args:
      process_index, process_count: this process, of how many.
      resume: continue this process's part (an existing, finished ``out`` of the same run:
        nothing to do). overwrite: replace an existing part (``out`` is replaced when the
        parts are merged).
      Others: as :func:`score`.

    Returns:
      :func:`score`'s summary of the part, with ``part`` (its path), ``process_index``,
      ``process_count``; or ``already_complete`` True.
    """
    out = _check_output(out, method, chunk)
    job = _job(db_path, method, h, convention, chunk, params, lam)
    chunks = process_shard(job.n_chunks, process_index, process_count)
    # a process beyond the last chunk gets no rows: start = stop = n
    rows = slice(min(job.n, chunks.start * job.chunk), min(job.n, chunks.stop * job.chunk))
    path = part_path(out, process_index, process_count)
    if out.exists():
        if not (resume or overwrite):
            raise OutputExistsError(out)
        if resume and not overwrite:
            if _finished(out, job):
                return {"grasps": rows.stop - rows.start, "chunks_scored": 0, "seconds": 0.0,
                        "grasps_per_s": None, "already_complete": True}
            raise ResumeError(f"out: {out} exists but is not the finished output of this run "
                              "(other database, options, or an unfinished single-process "
                              "run)")
    if path.exists() and not (resume or overwrite):
        raise OutputExistsError(path)
    part = dict(index=int(process_index), count=int(process_count), start=rows.start,
                stop=rows.stop)
    _open(path, job, resume, rows, part)
    t_start = time.perf_counter()
    done = _score_chunks(path, job, start=rows.start, devices=devices, progress=progress,
                         desc=f"{method} {pathlib.Path(db_path).name} "
                              f"[{process_index}/{process_count}]")
    summary = {**_summary(job, done, time.perf_counter() - t_start), "part": str(path),
               "process_index": int(process_index), "process_count": int(process_count)}
    if done.interrupted and not done.complete:
        raise ScoreInterrupted(summary, out)
    return summary


def score_distributed(db_path, out, **options) -> dict:
    """Score this process's part under ``jax.distributed``; process 0 then merges.

    Every process scores its part (:func:`score_part` with ``jax.process_index()`` of
    ``jax.process_count()``) and waits at a barrier until all have; process 0 then merges the
    parts into ``out`` (:func:`merge`, the parts removed) while the others wait at a second
    barrier. A process whose part failed still passes both barriers, so no process waits
    for it forever, and then raises; the merge then refuses its part. ``out`` must be on a
    file system every process sees.

    Args:
      options: those of :func:`score`.

    Returns:
      The part's summary; process 0's has ``merged``, :func:`merge`'s summary.
    """
    import jax

    from jaxgrasp import _distributed

    index, count = jax.process_index(), jax.process_count()
    error = summary = None
    try:
        summary = score_part(db_path, out, process_index=index, process_count=count, **options)
    except Exception as err:  # noqa: BLE001  (re-raised after the barriers)
        error = err
    _distributed.barrier("jaxgrasp-score-parts")
    try:
        if index == 0 and error is None and not summary.get("already_complete"):
            summary["merged"] = merge(out, count=count, overwrite=True)
    finally:
        _distributed.barrier("jaxgrasp-score-merged")
    if error is not None:
        raise error
    return summary


def _find_parts(out, count=None) -> dict:
    """``{process_count: {process_index: path}}`` of the part files of ``out``."""
    found = {}
    for p in sorted(out.parent.glob(glob.escape(out.name) + ".part-*-of-*.h5")):
        m = _PART_NAME.fullmatch(p.name[len(out.name):])
        if m and (count is None or int(m[2]) == count):
            found.setdefault(int(m[2]), {})[int(m[1])] = p
    return found


def _read_part(path, index, count):
    """The datasets and run key of a complete part file, checked against its name."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise MergeError(f"merge: {path}: not a readable HDF5 file ({err})") from None
    with f:
        part = _part_attr(f) if f.attrs.get("format") == _FORMAT else None
        if part is None or "run" not in f.attrs:
            raise MergeError(f"merge: {path}: not a part file of `jaxgrasp score`")
        key = f.attrs["run"]
        run = json.loads(key)
        want = process_shard(-(-run["n"] // run["chunk"]), index, count)
        start, stop = (min(run["n"], c * run["chunk"]) for c in (want.start, want.stop))
        if (part["index"], part["count"], part["start"], part["stop"]) != (
                index, count, start, stop) or f["value"].shape[0] != stop - start:
            raise MergeError(f"merge: {path}: holds rows {part['start']}..{part['stop']} of "
                             f"process {part['index']} of {part['count']}, expected rows "
                             f"{start}..{stop} of process {index} of {count}")
        committed = f["committed"][()]
        if not np.all(committed):
            raise MergeError(f"merge: {path}: {int(np.sum(~committed))} of {committed.size} "
                             f"chunks not committed; rerun process {index} with --resume")
        arrays = {name: f[name][()] for name in f if name != "committed"}
    if "object_id" in arrays:
        arrays["object_id"] = np.array([x.decode() if isinstance(x, bytes) else str(x)
                                        for x in arrays["object_id"]])
    return key, run, start, arrays


def merge(out, *, count: int | None = None, overwrite: bool = False,
          keep_parts: bool = False) -> dict:
    """Join the complete part files of ``out`` into ``out``, then remove the parts.

    ``out`` (``.h5``, ``.csv`` or ``.parquet``, written atomically) is the file one process
    scoring everything with the same options writes: the same rows and values, the same
    ``committed`` chunks (timings aside).

    Args:
      out: the output the parts belong to; the parts are ``out``'s :func:`part_path` files.
      count: merge the parts of this many processes (default: the only count present).
      overwrite: replace an existing ``out``. keep_parts: do not remove the parts.

    Returns:
      A summary dict: out, parts, grasps, status counts.

    Raises:
      MergeError naming the part: none found, one missing, not committed, of another run or
      of another process count. FileExistsError: ``out`` exists without ``overwrite``.
    """
    import h5py

    out = pathlib.Path(out)
    if out.suffix not in _SUFFIXES:
        raise ValueError(f"out: expected a .h5, .csv or .parquet path, got {out}")
    if out.suffix == ".parquet":
        _pyarrow()
    found = _find_parts(out, count)
    if not found:
        raise MergeError(f"merge: no part files {out.name}.part-<I>-of-"
                         f"{count if count is not None else '<N>'}.h5 in {out.parent}")
    if len(found) > 1:
        (a, pa), (b, pb) = sorted(found.items())[:2]
        raise MergeError(f"merge: {next(iter(pa.values()))} and {next(iter(pb.values()))} are "
                         f"parts of runs of {a} and {b} processes; remove the stale ones")
    (count, paths), = found.items()
    for i in range(count):
        if i not in paths:
            raise MergeError(f"merge: {part_path(out, i, count)} is missing")
    if out.exists() and not overwrite:
        raise FileExistsError(f"out: {out} exists; pass --overwrite to replace it")
    parts = []
    for i in range(count):
        key, run, start, arrays = _read_part(paths[i], i, count)
        if parts and key != parts[0][0]:
            raise MergeError(f"merge: {paths[i]} was written by another run (other database "
                             f"or options) than {paths[0]}")
        parts.append((key, run, start, arrays))
    key, run = parts[0][0], parts[0][1]
    n, nc, chunk = run["n"], run["nc"], run["chunk"]
    object_id = (np.concatenate([a["object_id"] for *_, a in parts])
                 if "object_id" in parts[0][3] else None)
    status = np.concatenate([a["status"] for *_, a in parts])
    target = _checkpoint(out)
    with atomic_path(target) as tmp, h5py.File(tmp, "w") as f:
        _layout(f, key, n, nc, -(-n // chunk), run["lam"], object_id)
        for _, _, start, arrays in parts:
            stop = start + arrays["value"].shape[0]
            for name in RESULT_FIELDS + (("lam",) if run["lam"] else ()):
                f[name][start:stop] = arrays[name]
            c0 = start // chunk
            f["seconds"][c0:c0 + arrays["seconds"].shape[0]] = arrays["seconds"]
        f["committed"][:] = True
    if _is_table(out):
        (_write_csv if out.suffix == ".csv" else _write_parquet)(target, out)
        target.unlink()
    if not keep_parts:
        for p in paths.values():
            p.unlink()
    return {"out": str(out), "parts": count, "grasps": n, "status": _status_counts(status)}
