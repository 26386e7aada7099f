"""Scoring a database chunk by chunk into a results file, resumably."""

from __future__ import annotations

import contextlib
import dataclasses
import pathlib
import time

import numpy as np

from jaxgrasp._checks import check_h
from jaxgrasp._params import DEFAULTS
from jaxgrasp.scoring._files import (
    OutputExistsError, ResumeError, ScoreInterrupted, check_params, checkpoint_of,
    create, is_table, output_path, part_attr, run_key, write_csv, write_parquet,
)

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
        return run_key(self.db_path, self.n, self.nc, self.method, self.h, self.convention,
                        self.chunk, self.defaults, self.lam)


def job_of(db_path, method, h, convention, chunk, params, lam) -> _Job:
    import jaxgrasp
    from jaxgrasp import db as dbmod

    data = dbmod.read(db_path)
    if method == "exact" and data.nc > jaxgrasp.EXACT_NC_LIMIT:
        raise ValueError(f"method: exact PGR of nc = {data.nc} padded contacts is too large "
                         "here; use h1 or h2")
    if method == "h2":
        check_h(h, data.nc)
    defaults = {**DEFAULTS, **(params or {})}
    check_params(defaults)
    stored = data.params()
    if stored:
        # per-grasp values of the database, where it has them: row by row
        per = {k: np.broadcast_to(stored.get(k, defaults[k]), (data.n,)) for k in defaults}
        check_params(per, where=f"{db_path}: dataset")
    return _Job(str(db_path), data, method, h, convention, int(chunk), defaults, bool(lam))


def open_results(path, job, resume, rows, part=None):
    """Check a results file of ``job`` to resume, or create it for database rows ``rows``."""
    import h5py

    if path.exists() and resume:
        with h5py.File(path, "r") as f:
            if f.attrs.get("run") != job.key or part_attr(f) != part:
                raise ResumeError(f"out: {path} was written by another run (other database, "
                                  "options or number of processes)")
    else:
        object_id = job.data.object_id
        create(path, job.key, rows.stop - rows.start, job.nc,
                -(-(rows.stop - rows.start) // job.chunk), job.lam,
                None if object_id is None else object_id[rows], part)


@dataclasses.dataclass(frozen=True)
class _Scored:
    """What one call of :func:`score_chunks` did."""

    chunks: int
    rows: int
    complete: bool
    status: np.ndarray  # (rows of the file,) -1 where not scored yet
    seconds: np.ndarray  # (chunks,) of this call, in order
    interrupted: bool = False  # stopped by Ctrl-C at a chunk boundary


def score_chunks(path, job, *, start, devices, progress, desc) -> _Scored:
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


def status_counts(status) -> dict:
    from jaxgrasp._result import Status

    status = np.asarray(status)
    return {Status(int(s)).name: int(np.sum(status == s)) for s in np.unique(status) if s >= 0}


def summary_of(job, done: _Scored, seconds) -> dict:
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
            "status": status_counts(done.status)}


def check_output(out, method, chunk, *, resume: bool, overwrite: bool) -> pathlib.Path:
    """Check what of a run's output needs no database, before anything starts: the method,
    the chunk, the suffix, and that an existing ``out`` comes with resume or overwrite."""
    out = output_path(out, method, chunk)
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
    out = output_path(out, method, chunk)
    job = job_of(db_path, method, h, convention, chunk, params, lam)
    table = is_table(out)
    ckpt = checkpoint_of(out)
    if out.exists() and not (resume or overwrite):
        raise OutputExistsError(out)
    if table and out.exists() and resume:
        return {"grasps": job.n, "chunks_scored": 0, "seconds": 0.0,
                "grasps_per_s": None, "already_complete": True}
    open_results(ckpt, job, resume, slice(0, job.n))
    t_start = time.perf_counter()
    done = score_chunks(ckpt, job, start=0, devices=devices, progress=progress,
                         desc=f"{method} {pathlib.Path(db_path).name}")
    seconds = time.perf_counter() - t_start
    if table and done.complete:
        (write_csv if out.suffix == ".csv" else write_parquet)(ckpt, out)
        ckpt.unlink()
    summary = summary_of(job, done, seconds)
    if done.interrupted and not done.complete:
        raise ScoreInterrupted(summary, out)
    return summary
