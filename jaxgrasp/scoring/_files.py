"""The results file: its layout, reading it, the CSV and Parquet tables, the output checks."""

from __future__ import annotations

import json
import pathlib
import re

import numpy as np

from jaxgrasp._checks import METHODS as PGR_METHODS
from jaxgrasp._checks import check_chunk, check_method
from jaxgrasp._io import atomic_path
from jaxgrasp._result import Status

#: the ``method`` of a run: PCR, or one of :func:`jaxgrasp.pgr`'s (their one list)
#: the classical measures, computed in closed form (no search, no states, no counts):
#: the Ferrari-Canny L1 epsilon, sigma_min(G), the isotropy index (jaxgrasp.measures)
MEASURE_METHODS = ("fc_l1", "sigma_min_G", "isotropy")
#: the methods before these are the robustness measures (PCR, and the PGR's searches)
OTHER_METHODS = ("pcr",) + MEASURE_METHODS
METHODS = ("pcr",) + PGR_METHODS + MEASURE_METHODS
#: statuses whose rows have no contact states (no feasible configuration, or a grasp that
#: could not be scored: the engine's states are stand-ins) and whose rows have no
#: configuration counts either (stand-in grasps); such fields are left empty
NO_STATES = (Status.NONFINITE, Status.INVALID, Status.INFEASIBLE)
NO_COUNTS = (Status.NONFINITE, Status.INVALID)
RESULT_FIELDS = ("value", "status", "states", "n_configurations", "n_solved")
SUFFIXES = (".h5", ".hdf5", ".csv", ".parquet")
FORMAT = "jaxgrasp-results"
PART_NAME = re.compile(r"\.part-(\d+)-of-(\d+)\.h5")


class ResumeError(ValueError):
    """An existing results file does not belong to this run (``reason`` says why; the
    remedy is to overwrite it)."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(f"{reason}; pass overwrite=True to score it again")


class OutputExistsError(FileExistsError):
    """``out`` exists, or the checkpoint of an unfinished run into ``out``, and neither
    resume nor overwrite was asked for. ``path``: the file that exists; ``out``: the output
    it belongs to (``path`` itself, or the CSV / Parquet file of a checkpoint)."""

    def __init__(self, path, out=None):
        self.path = pathlib.Path(path)
        self.out = self.path if out is None else pathlib.Path(out)
        super().__init__(f"out: {self.what()}; pass resume=True to continue it or "
                         "overwrite=True to replace it")

    def what(self) -> str:
        """The file that exists, in words."""
        if self.path == self.out:
            return f"{self.path} exists"
        return f"{self.path} exists (the checkpoint of an unfinished run into {self.out})"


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


def run_key(db_path, n, nc, method, h, convention, chunk, params, lam):
    return json.dumps(dict(db=str(pathlib.Path(db_path).resolve()), n=n, nc=nc, method=method,
                           h=h if method == "h2" else None, convention=convention, chunk=chunk,
                           params=params, lam=bool(lam)), sort_keys=True)


def layout(f, key, n, nc, n_chunks, lam, object_id):
    """Fill an open, empty HDF5 file with the datasets of n unscored rows."""
    import h5py

    f.attrs["format"] = FORMAT
    f.attrs["run"] = key
    f.attrs["jaxgrasp_version"] = _version()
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


def create(path, key, n, nc, n_chunks, lam, object_id, part=None):
    import h5py

    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        layout(f, key, n, nc, n_chunks, lam, object_id)
        if part is not None:
            f.attrs["part"] = json.dumps(part, sort_keys=True)


def part_attr(f):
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
    if path.suffix not in SUFFIXES:
        raise NotResultsError(f"{path}: not a results file of `jaxgrasp score` (expected "
                              f"{', '.join(SUFFIXES)})")
    need = ("index", "value", "status", "states", "n_configurations", "n_solved")
    if path.suffix == ".parquet":
        try:
            table = pyarrow_module().parquet.read_table(path).to_pydict()
        except Exception as err:  # noqa: BLE001 - pyarrow's many error types
            raise NotResultsError(f"{path}: not a readable Parquet file ({err})") from None
        _require_columns(path, table, need)
        out = {k: np.asarray(v) for k, v in table.items()}
        out["states"] = list(table["states"])
        for name in ("n_configurations", "n_solved"):  # null: no counts, 0 as in HDF5
            out[name] = np.array([0 if v is None else v for v in table[name]], np.int64)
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
               # empty: no counts, 0 as in HDF5
               **{k: np.array([int(r[k] or 0) for r in rows], np.int64)
                  for k in ("n_configurations", "n_solved")}}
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
        if f.attrs.get("format") != FORMAT:
            missing = [k for k in ("committed",) + RESULT_FIELDS if k not in f]
            raise NotResultsError(f"{path}: not a results file of `jaxgrasp score` ("
                                  + (f"no dataset {missing[0]!r}" if missing else
                                     f"no attribute format = {FORMAT!r}") + ")")
        committed = f["committed"][()]
        chunk = json.loads(f.attrs["run"])["chunk"]
        part = part_attr(f)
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


def pyarrow_module():
    try:
        import pyarrow
        import pyarrow.parquet  # noqa: F401
    except ImportError as err:
        raise ImportError("a .parquet output needs pyarrow: pip install pyarrow (or the "
                          "'parquet' extra of jaxgrasp)") from err
    return pyarrow


def _status_name(code) -> str:
    return Status(int(code)).name


def _states_text(row) -> str:
    """The states of a grasp's real contacts as digits (a padded contact, and every contact
    of a row without states, is 0 in the HDF5 results and has no digit here)."""
    return "".join(str(int(s)) for s in row if s != 0)


def has_states(status) -> np.ndarray:
    """Per row: whether its states are those of the configuration its value comes from."""
    return ~np.isin(np.asarray(status), np.asarray(NO_STATES, np.int32))


def has_counts(status) -> np.ndarray:
    """Per row: whether its configuration counts are those of its own search."""
    return ~np.isin(np.asarray(status), np.asarray(NO_COUNTS, np.int32))


def _version() -> str:
    from jaxgrasp import __version__

    return __version__


def provenance(res) -> dict:
    """What made a results file: the jaxgrasp version and the run's options (method, h,
    convention, chunk, the parameters' defaults, lam, the database)."""
    return {"jaxgrasp_version": _version(), "run": res.get("run", {})}


def write_provenance(res, out) -> pathlib.Path:
    """``OUT.json`` beside a CSV output (a CSV has no room for it), atomically."""
    side = out.with_name(out.name + ".json")
    with atomic_path(side) as tmp:
        pathlib.Path(tmp).write_text(json.dumps(provenance(res), indent=1, sort_keys=True) + "\n")
    return side


def _count_or_none(res, name, j):
    """A row's configuration count, None where it has none (a row without counts, or a
    closed-form measure, which searches no configuration)."""
    if res.get("run", {}).get("method") in MEASURE_METHODS:
        return None
    return int(res[name][j]) if has_counts(res["status"][j]) else None


def write_parquet(ckpt, out):
    pa = pyarrow_module()
    res = read_results(ckpt)
    cols = {"index": res["index"], "value": res["value"], "status": res["status"],
            "status_name": [_status_name(s) for s in res["status"]],
            "states": [_states_text(row) for row in res["states"]],
            # None (null) where the row has no counts
            **{k: [_count_or_none(res, k, j) for j in range(len(res["status"]))]
               for k in ("n_configurations", "n_solved")}}
    if "object_id" in res:
        cols["object_id"] = list(res["object_id"])
    table = pa.table(cols).replace_schema_metadata(
        {k: json.dumps(v) for k, v in provenance(res).items()})
    with atomic_path(out) as tmp:
        pa.parquet.write_table(table, tmp)


def write_csv(ckpt, out):
    import csv

    res = read_results(ckpt)
    with atomic_path(out) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        cols = ["index", "value", "status", "status_name", "states", "n_configurations",
                "n_solved"]
        has_id = "object_id" in res
        w.writerow(cols + (["object_id"] if has_id else []))
        for j, i in enumerate(res["index"]):
            counts = ["" if c is None else c for c in (
                _count_or_none(res, "n_configurations", j), _count_or_none(res, "n_solved", j))]
            row = [int(i), repr(float(res["value"][j])), int(res["status"][j]),
                   _status_name(res["status"][j]), _states_text(res["states"][j]), *counts]
            w.writerow(row + ([res["object_id"][j]] if has_id else []))
    write_provenance(res, out)


def output_path(out, method, chunk) -> pathlib.Path:
    """Check the options that need no database; returns ``out`` as a path."""
    check_method(method, others=OTHER_METHODS)
    check_chunk(chunk)
    out = pathlib.Path(out)
    if out.suffix not in SUFFIXES:
        raise ValueError(f"out: expected a .h5, .csv or .parquet path, got {out}")
    if not out.parent.is_dir():
        raise ValueError(f"out: no folder {out.parent} for {out.name} (expected an existing "
                         "folder)")
    if out.suffix == ".parquet":
        pyarrow_module()  # fail before any work
    return out


def is_table(out) -> bool:
    """A CSV / Parquet output is written whole at the end from an HDF5 checkpoint."""
    return pathlib.Path(out).suffix in (".csv", ".parquet")


def checkpoint_of(out) -> pathlib.Path:
    return out.with_name(out.name + ".ckpt.h5") if is_table(out) else out


def checkpoint_path(out) -> pathlib.Path:
    """The HDF5 file a run into ``out`` commits its chunks to (``out`` itself, or the
    checkpoint of a CSV / Parquet output)."""
    return checkpoint_of(pathlib.Path(out))
