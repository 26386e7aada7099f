"""Several processes: each scores its block into a part file; merge joins them."""

from __future__ import annotations

import glob
import json
import pathlib
import time

import numpy as np

from jaxgrasp._checks import n_devices
from jaxgrasp._distributed import process_shard
from jaxgrasp._io import atomic_path
from jaxgrasp.scoring._files import (
    FORMAT, PART_NAME, RESULT_FIELDS, SUFFIXES, MergeError, OutputExistsError, ResumeError,
    ScoreInterrupted, checkpoint_of, is_table, layout, part_attr, part_path, pyarrow_module,
    write_csv, write_parquet,
)
from jaxgrasp.scoring._run import (
    check_output, job_of, open_results, score_chunks, status_counts, summary_of,
)

def _finished(out, job) -> bool:
    """Whether ``out`` is the finished output of ``job`` (a table output cannot say whose
    it is; it was only ever written complete)."""
    import h5py

    if is_table(out):
        return True
    with h5py.File(out, "r") as f:
        return (f.attrs.get("run") == job.key and part_attr(f) is None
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
    # an existing out (or checkpoint) without resume / overwrite is refused here
    out = check_output(out, method, chunk, resume=resume, overwrite=overwrite)
    n_devices(devices)
    job = job_of(db_path, method, h, convention, chunk, params, lam)
    chunks = process_shard(job.n_chunks, process_index, process_count)
    # a process beyond the last chunk gets no rows: start = stop = n
    rows = slice(min(job.n, chunks.start * job.chunk), min(job.n, chunks.stop * job.chunk))
    path = part_path(out, process_index, process_count)
    if out.exists() and resume:
        if _finished(out, job):
            return {"grasps": rows.stop - rows.start, "chunks_scored": 0, "seconds": 0.0,
                    "grasps_per_s": None, "already_complete": True}
        raise ResumeError(f"out: {out} exists but is not the finished output of this run "
                          "(other database, options, or an unfinished single-process run)")
    if path.exists() and not (resume or overwrite):
        raise OutputExistsError(path)
    part = dict(index=int(process_index), count=int(process_count), start=rows.start,
                stop=rows.stop)
    open_results(path, job, resume, rows, part)
    t_start = time.perf_counter()
    done = score_chunks(path, job, start=rows.start, devices=devices, progress=progress,
                         desc=f"{method} {pathlib.Path(db_path).name} "
                              f"[{process_index}/{process_count}]")
    summary = {**summary_of(job, done, time.perf_counter() - t_start), "part": str(path),
               "process_index": int(process_index), "process_count": int(process_count)}
    if done.interrupted and not done.complete:
        raise ScoreInterrupted(summary, path)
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
        m = PART_NAME.fullmatch(p.name[len(out.name):])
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
        part = part_attr(f) if f.attrs.get("format") == FORMAT else None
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
    if out.suffix not in SUFFIXES:
        raise ValueError(f"out: expected a .h5, .csv or .parquet path, got {out}")
    if out.suffix == ".parquet":
        pyarrow_module()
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
    target = checkpoint_of(out)
    with atomic_path(target) as tmp, h5py.File(tmp, "w") as f:
        layout(f, key, n, nc, -(-n // chunk), run["lam"], object_id)
        for _, _, start, arrays in parts:
            stop = start + arrays["value"].shape[0]
            for name in RESULT_FIELDS + (("lam",) if run["lam"] else ()):
                f[name][start:stop] = arrays[name]
            c0 = start // chunk
            f["seconds"][c0:c0 + arrays["seconds"].shape[0]] = arrays["seconds"]
        f["committed"][:] = True
    if is_table(out):
        (write_csv if out.suffix == ".csv" else write_parquet)(target, out)
        target.unlink()
    if not keep_parts:
        for p in paths.values():
            p.unlink()
    return {"out": str(out), "parts": count, "grasps": n, "status": status_counts(status)}
