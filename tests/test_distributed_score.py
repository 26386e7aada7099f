"""`jaxgrasp score` under jax.distributed: parts per process, resumption, `jaxgrasp merge`."""

from __future__ import annotations

import importlib.util
import json
import os
import pathlib
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from jaxgrasp import _distributed, db, scoring  # noqa: E402
from jaxgrasp._cli import main  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
# one CPU device per process, and none of the parent's XLA flags (its device count)
ENV = {**{k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}, "JAXGRASP_CPU_DEVICES": "1"}
DATASETS = ("value", "status", "states", "n_configurations", "n_solved", "object_id",
            "committed")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "jaxgrasp", *map(str, args)], env=ENV,
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _start(index, port, *args):
    return subprocess.Popen(
        [sys.executable, "-m", "jaxgrasp", *map(str, args), "--coordinator", f"localhost:{port}",
         "--num-processes", "2", "--process-id", str(index)],
        env=ENV, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(procs, timeout=300):
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=timeout))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return outs


def _committed(path):
    try:
        with h5py.File(path, "r", locking=False) as f:
            return int(f["committed"][()].sum()), int(f["committed"].shape[0])
    except (OSError, KeyError):
        return 0, None


def _assert_same_file(got, want):
    with h5py.File(got, "r") as a, h5py.File(want, "r") as b:
        assert dict(a.attrs) == dict(b.attrs)
        assert sorted(a) == sorted(b)
        for name in DATASETS:
            np.testing.assert_array_equal(a[name][()], b[name][()], err_msg=name)


@pytest.fixture(scope="module")
def small_db(tmp_path_factory):
    path = tmp_path_factory.mktemp("db") / "small.h5"
    db.example_db(path, n=30, nc_range=(3, 4), seed=5)
    return path


def test_import_then_initialize():
    # `jaxgrasp score --coordinator ...` starts jax.distributed after importing jaxgrasp and
    # calling its setup: neither may start an XLA backend (e.g. by creating a device array)
    code = ("import jaxgrasp, jax; jaxgrasp.setup(); jax.distributed.initialize("
            f"coordinator_address='localhost:{_free_port()}', num_processes=1, process_id=0); "
            "jax.distributed.shutdown()")
    r = subprocess.run([sys.executable, "-c", code], env=ENV, cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_two_processes_killed_resumed_merged_equal_one(tmp_path):
    path = tmp_path / "db.h5"
    r = _cli("example-db", path, "--n", 602, "--nc-min", 3, "--nc-max", 4, "--seed", 4)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "res.h5"
    opts = ("score", path, "--out", out, "--method", "pcr", "--chunk", 4, "--quiet")
    port = _free_port()
    procs = [_start(i, port, *opts) for i in range(2)]
    parts = [scoring.part_path(out, i, 2) for i in range(2)]
    deadline = time.time() + 240
    while time.time() < deadline and all(p.poll() is None for p in procs):
        if _committed(parts[1])[0] >= 1:
            procs[1].send_signal(signal.SIGKILL)  # mid-run, possibly mid-chunk
            # the job ends with it (JAX's runtime would stop process 0 once it noticed)
            procs[0].send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    outs = _finish(procs, timeout=60)
    assert procs[1].returncode == -signal.SIGKILL, \
        f"process 1 ended before it was killed: {outs[1][1][-3000:]}"
    killed = [scoring.read_results(p) for p in parts]  # readable: the committed chunks
    done, total = _committed(parts[1])
    assert 1 <= done < total and not out.exists()
    np.testing.assert_array_equal(killed[1]["index"][:4], [304, 305, 306, 307])  # chunk 76 on
    r = _cli("merge", out)  # incomplete parts are refused, naming one
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "part-" in r.stderr and "chunks not committed; rerun process" in r.stderr

    # the whole command again, with --resume: each process continues its part, process 0
    # waits at the barrier for the other and merges
    port = _free_port()
    procs = [_start(i, port, *opts, "--resume") for i in range(2)]
    outs = _finish(procs)
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    summaries = [json.loads(err.strip().splitlines()[-1]) for _, err in outs]
    assert summaries[1]["chunks_scored"] == total - done
    assert summaries[0]["merged"]["grasps"] == 602 and "merged" not in summaries[1]
    assert not any(p.exists() for p in parts)  # removed once merged

    single = tmp_path / "single.h5"
    r = _cli(*opts[:3], single, *opts[4:])
    assert r.returncode == 0, r.stderr
    _assert_same_file(out, single)
    merged = scoring.read_results(out)
    for k in killed:  # the rows committed before the kill kept their values
        np.testing.assert_array_equal(merged["value"][k["index"]], k["value"])


@pytest.mark.timeout(300)
def test_merge_to_tables_and_refusals(small_db, tmp_path, capsys):
    def merge(*args):  # the command, in this process (it starts no runtime)
        code = main(["merge", *map(str, args)])
        return code, capsys.readouterr().err
    opts = dict(method="pcr", chunk=4, progress=False)
    single = tmp_path / "single.csv"
    scoring.score(small_db, single, **opts)
    out = tmp_path / "res.csv"
    # 30 grasps, 8 chunks over 3 processes: 3, 3, 2 chunks, the last one padded
    for i in range(3):
        s = scoring.score_part(small_db, out, process_index=i, process_count=3, **opts)
        assert s["complete"] and s["grasps"] == (12, 12, 6)[i]
    stale = tmp_path / "stale"
    stale.mkdir()
    for p in tmp_path.glob("res.csv.part-*"):
        shutil.copy(p, stale / p.name)
    code, err = merge(out)
    assert code == 0, err
    assert out.read_text() == single.read_text()
    # each CSV with its provenance beside it (the version and the run's options)
    assert sorted(x.name for x in tmp_path.iterdir()) == [
        "res.csv", "res.csv.json", "single.csv", "single.csv.json", "stale"]
    assert (json.loads((tmp_path / "res.csv.json").read_text())
            == json.loads((tmp_path / "single.csv.json").read_text()))
    many = tmp_path / "many.h5"  # more processes than chunks: the last ones get no rows
    for i in range(10):
        scoring.score_part(small_db, many, process_index=i, process_count=10, **opts)
    assert merge(many)[0] == 0
    np.testing.assert_array_equal(scoring.read_results(many)["value"],
                                  scoring.read_results(single)["value"])
    many.unlink()
    if importlib.util.find_spec("pyarrow") is not None:
        pq = tmp_path / "res.parquet"
        for p in stale.iterdir():
            shutil.copy(p, tmp_path / p.name.replace("res.csv", "res.parquet"))
        assert merge(pq)[0] == 0
        got, want = scoring.read_results(pq), scoring.read_results(single)
        np.testing.assert_array_equal(got["value"], want["value"])
        np.testing.assert_array_equal(got["index"], np.arange(30))

    bad = stale / "res.csv"
    part = [scoring.part_path(bad, i, 3) for i in range(3)]
    code, err = merge(bad, "--keep-parts")  # the copies merge as well, and stay
    assert code == 0 and all(p.exists() for p in part), err
    code, err = merge(bad)
    assert code == 2 and "--overwrite" in err
    bad.unlink()
    with h5py.File(part[2], "r+") as f:
        run = json.loads(f.attrs["run"])
        f.attrs["run"] = json.dumps({**run, "method": "h2"}, sort_keys=True)
    shutil.copy(part[0], stale / "res.csv.part-0-of-2.h5")
    cases = [(None, "parts of runs of 2 and 3 processes"),
             ("res.csv.part-0-of-2.h5", "res.csv.part-2-of-3.h5 was written by another run"),
             ("res.csv.part-2-of-3.h5", "res.csv.part-2-of-3.h5 is missing")]
    for remove, message in cases:
        if remove:
            (stale / remove).unlink()
        code, err = merge(bad)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
        assert not bad.exists()
    code, err = merge(tmp_path / "none.h5")
    assert code == 2 and "no part files none.h5.part-<I>-of-<N>.h5" in err


@pytest.mark.parametrize("args,message", [
    (["--coordinator", "nohost"], "--coordinator: expected HOST:PORT"),
    (["--coordinator", "localhost:99999", "--num-processes", "2", "--process-id", "0"],
     "--coordinator: expected HOST:PORT"),
    (["--num-processes", "0", "--process-id", "0", "--coordinator", "h:1"],
     "--num-processes: expected a positive integer, got '0'"),
    (["--num-processes", "two"], "--num-processes: expected a positive integer"),
    (["--num-processes", "2", "--process-id", "2", "--coordinator", "h:1"],
     "--process-id: expected an integer in [0, 1]"),
    (["--num-processes", "2", "--process-id", "-1", "--coordinator", "h:1"],
     "--process-id: expected a non-negative integer"),
    (["--num-processes", "2", "--process-id", "1"], "--coordinator: missing"),
    (["--distributed", "off", "--process-id", "1"], "--distributed off: contradicts"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "1", "--out", "x.txt"],
     "expected a .h5, .csv or .parquet"),
])
def test_cli_option_errors(small_db, tmp_path, capsys, args, message):
    # refused before anything starts, so the command can run inside the test process
    out = ["--out", tmp_path / "o.h5"] if "--out" not in args else []
    argv = ["score", small_db, *out, *[tmp_path / a if a == "x.txt" else a for a in args]]
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []


def test_launch_options_and_cluster_detection():
    slurm = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n[01-02]", "SLURM_NTASKS": "4",
             "SLURM_PROCID": "2", "SLURM_LOCALID": "0"}
    launch = _distributed.launch_options
    assert launch(environ={}) == _distributed.Launch(False)
    assert launch(environ=slurm) == _distributed.Launch(True)  # JAX reads the rest
    assert launch(environ={**slurm, "SLURM_NTASKS": "1"}) == _distributed.Launch(False)
    assert launch("off", environ=slurm) == _distributed.Launch(False)
    assert launch(environ={"OMPI_MCA_orte_hnp_uri": "1.0;tcp://10.0.0.1:1",
                           "OMPI_COMM_WORLD_SIZE": "2"}).distributed
    assert launch("on", environ={}) == _distributed.Launch(True)
    assert launch(coordinator="h:5", num_processes="3", process_id="1", environ={}) == \
        _distributed.Launch(True, "h:5", 3, 1)
    assert launch(coordinator="[::1]:5", num_processes=1, process_id=0, environ={}) == \
        _distributed.Launch(False)  # one process: the plain run
    assert launch(process_id="1", environ=slurm) == _distributed.Launch(True, None, None, 1)
    with pytest.raises(ValueError, match="--num-processes, --process-id: missing"):
        launch(coordinator="h:5", environ={})
