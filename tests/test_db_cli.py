"""Grasp databases (HDF5 / NPZ) and the `jaxgrasp score / example-db / plot` commands."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

import jaxgrasp  # noqa: E402
from jaxgrasp import db, hands, scoring  # noqa: E402


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "jaxgrasp", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    path = tmp_path_factory.mktemp("db") / "ex.h5"
    db.example_db(path, n=40, nc_range=(3, 5), seed=1)
    return path


def test_roundtrip_and_mixed_nc(tmp_path):
    hand = hands.paradigmatic()
    gs = [hand.grasp(hands.reference_contacts(nc)) for nc in (3, 5, 4)]
    arrays = db.from_grasps(gs, object_ids=["a", "b", "c"])
    for name in ("x.h5", "x.npz"):
        path = db.write(tmp_path / name, arrays, source="test")
        d = db.read(path)
        assert (d.n, d.nc, d.nq, d.nz) == (3, 5, 21, 3)
        np.testing.assert_array_equal(d.mask.sum(1), [3, 5, 4])
        np.testing.assert_array_equal(d.object_id, ["a", "b", "c"])
        g = d.grasps([2])
        np.testing.assert_allclose(g.points[0, :4], gs[2].points, atol=0)
        np.testing.assert_allclose(g.J[0, :12], gs[2].J, atol=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.h5", "x.npz"]  # no temp files


def test_layout_errors_name_the_dataset(tmp_path):
    arrays = db.from_grasps([hands.paradigmatic().grasp(hands.reference_contacts(3))])
    bad = dict(arrays, J=arrays["J"][:, :6])
    with pytest.raises(db.LayoutError, match="'J' expected shape"):
        db.write(tmp_path / "bad.h5", bad)
    np.savez(tmp_path / "missing.npz", **{k: v for k, v in arrays.items() if k != "normals"})
    with pytest.raises(db.LayoutError, match="missing dataset 'normals'"):
        db.read(tmp_path / "missing.npz")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(db.LayoutError, match="not a readable HDF5"):
        db.read(tmp_path / "junk.h5")
    with pytest.raises(FileNotFoundError):
        db.read(tmp_path / "none.h5")


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_score_values_interruption_and_resume(example, tmp_path, monkeypatch):
    d = db.read(example)
    full = scoring.score(example, tmp_path / "full.h5", method="exact", chunk=8,
                        progress=False)
    assert full["complete"] and full["status"] == {"CONVERGED": 40}
    ref = scoring.read_results(tmp_path / "full.h5")
    # the steady rate: the later chunks' own rows over their own seconds, each chunk timed
    # from reading its grasps to its results on the host (the last one too: a whole chunk's
    # search, not only its writing)
    secs = ref["seconds"]
    assert full["chunks_scored"] == 5 and secs.shape == (5,)
    assert full["steady_grasps_per_s"] == pytest.approx(32 / secs[1:].sum(), rel=1e-12)
    assert secs[-1] > 0.2 * np.median(secs[1:-1]), secs
    # against the direct, unpadded computation
    for i in (0, 7, 33):
        k = int(d.mask[i].sum())
        g = jaxgrasp.make_grasp(d.arrays["points"][i, :k], d.arrays["normals"][i, :k],
                                d.arrays["J"][i, :3 * k], d.arrays["S"],
                                center=d.arrays["center"][i])
        r = jaxgrasp.pgr(g)
        np.testing.assert_allclose(ref["value"][i], r.value, rtol=1e-10)
        assert "".join(map(str, ref["states"][i][:k])) == "".join(map(str, r.states.tolist()))
    # Ctrl-C while the third chunk is being scored: it is still committed, and no fourth one
    # starts; then resumed: the same rows, nothing scored twice
    part = tmp_path / "part.h5"
    starts = []

    def pgr_then_ctrl_c(*args, **kwargs):
        starts.append(1)
        if len(starts) == 3:  # to the process, as a terminal's Ctrl-C (the chunks are
            os.kill(os.getpid(), signal.SIGINT)  # scored on a thread of their own)
        return pgr(*args, **kwargs)

    pgr = jaxgrasp.pgr
    monkeypatch.setattr(jaxgrasp, "pgr", pgr_then_ctrl_c)
    with pytest.raises(scoring.ScoreInterrupted) as stopped:
        scoring.score(example, part, method="exact", chunk=8, progress=False)
    monkeypatch.setattr(jaxgrasp, "pgr", pgr)
    s1 = stopped.value.summary
    assert not s1["complete"] and s1["scored_rows"] == 24 and len(starts) == 3
    s2 = scoring.score(example, part, method="exact", chunk=8, progress=False, resume=True)
    assert s2["complete"] and s2["chunks_scored"] == 2
    assert s2["steady_grasps_per_s"] is None and "2 chunks scored in this run; a steady " \
        "rate needs 3" in s2["steady_grasps_per_s_missing"]
    got = scoring.read_results(part)
    np.testing.assert_array_equal(got["index"], np.arange(40))
    np.testing.assert_array_equal(got["value"], ref["value"])
    np.testing.assert_array_equal(got["states"], ref["states"])
    with pytest.raises(scoring.ResumeError, match="another run"):
        scoring.score(example, part, method="h2", chunk=8, progress=False, resume=True)
    with pytest.raises(scoring.OutputExistsError, match="resume=True"):
        scoring.score(example, part, method="exact", chunk=8, progress=False)


def _wait_for_chunks(proc, out, n, timeout=600):
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        try:
            with h5py.File(out, "r", locking=False) as f:
                if int(f["committed"][()].sum()) >= n:
                    return True
        except (OSError, KeyError):
            pass
        time.sleep(0.02)
    return False


def _check_resumed(out, dbf, before, every):
    """The resumed PCR results of database ``dbf``: every row, the rows scored ``before`` the
    stop unchanged, and every ``every``-th row equal to the direct computation."""
    d = db.read(dbf)
    resumed = scoring.read_results(out)
    np.testing.assert_array_equal(resumed["index"], np.arange(d.n))
    np.testing.assert_array_equal(resumed["value"][before["index"]], before["value"])
    rows = np.arange(0, d.n, every)
    direct = jaxgrasp.pcr(d.grasps(rows), contact_mask=d.mask[rows])
    np.testing.assert_allclose(resumed["value"][rows], direct.value, rtol=1e-12)
    return resumed


class _Stderr:
    """The lines a process writes to stderr, each with the time it arrived (read on a thread:
    tqdm's bar ends its updates with carriage returns, so those count as line ends too)."""

    def __init__(self, proc):
        import threading

        self.lines = []
        self._stream = proc.stderr
        self._thread = threading.Thread(target=self._read, args=(proc.stderr,), daemon=True)
        self._thread.start()

    def _read(self, stream):
        self.partial = (None, "")  # the line being written: (when it began, its text)
        for ch in iter(lambda: stream.read(1), ""):
            t, buf = self.partial
            if ch in "\r\n":
                if buf:
                    self.lines.append((t, buf))
                self.partial = (None, "")
            else:
                self.partial = (time.time() if t is None else t, buf + ch)
        if self.partial[1]:
            self.lines.append(self.partial)

    def wait_for(self, words, timeout=600):
        """The time the first line with ``words`` began (None after ``timeout`` s); the line
        being written counts (a line ended only when its step is done)."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            for t, line in list(self.lines) + [getattr(self, "partial", (None, ""))]:
                if words in line:
                    return t
            if not self._thread.is_alive():
                return None
            time.sleep(0.01)
        return None

    def text(self):
        """Everything, once the process has closed its stderr."""
        self._thread.join(timeout=60)
        self._stream.close()
        return "\n".join(line for _, line in self.lines)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_ctrl_c_is_answered_at_once_and_the_checkpoint_is_guarded(tmp_path):
    dbf = tmp_path / "db.h5"
    rc, err = _run_main("example-db", dbf, "--n", 1200, "--nc-min", 3, "--nc-max", 4, "--seed", 3)
    assert rc == 0, err
    out = tmp_path / "pcr.csv"
    ckpt = scoring.checkpoint_path(out)
    assert ckpt.name == "pcr.csv.ckpt.h5"
    cmd = [sys.executable, "-m", "jaxgrasp", "score", str(dbf), "--out", str(out), "--method",
           "pcr", "--chunk", "8"]
    env = dict(os.environ, JAXGRASP_CPU_DEVICES="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=env)
    err = _Stderr(proc)
    assert _wait_for_chunks(proc, ckpt, 3), "the run finished before it could be interrupted"
    sent = time.time()
    os.kill(proc.pid, signal.SIGINT)
    answered = err.wait_for("Ctrl-C: stopping once the chunk being scored is committed")
    proc.wait(timeout=120)
    text = err.text()
    assert answered is not None and answered - sent < 2.0, text  # at once, not at the chunk's end
    assert proc.returncode == 130, text
    assert f"committed to {ckpt} (for {out}); to score the rest, run the same command with " \
           "--resume" in text and "Traceback" not in text, text
    assert not out.exists()
    stopped = scoring.read_results(ckpt)
    assert 3 * 8 <= len(stopped["index"]) < 1200 and len(stopped["index"]) % 8 == 0
    # the same command again: the checkpoint is refused, named, and left as it was
    before = ckpt.read_bytes()
    rc, err = _run_main(*cmd[3:])
    assert rc == 2 and err.count("\n") == 1, err
    assert f"{ckpt} exists (the checkpoint of an unfinished run into {out}); pass --resume to " \
           "continue it or --overwrite to replace it" in err, err
    rc, err = _run_main(*cmd[3:], "--resume", "--overwrite")
    assert rc == 2 and "--resume, --overwrite: expected at most one" in err, err
    assert ckpt.read_bytes() == before and not out.exists()
    rc, err = _run_main(*cmd[3:], "--resume", "--quiet")  # the same command, in this process
    assert rc == 0, err
    assert out.exists() and not ckpt.exists()
    _check_resumed(out, dbf, stopped, every=7)


@pytest.mark.timeout(600)
def test_a_second_ctrl_c_stops_at_once_with_the_hint(tmp_path):
    dbf = tmp_path / "db.h5"
    db.example_db(dbf, n=600, nc_range=(3, 4), seed=6)
    out = tmp_path / "h1.h5"
    # the first chunk compiles a program no other test uses: Ctrl-C comes while it compiles
    cmd = [sys.executable, "-m", "jaxgrasp", "score", str(dbf), "--out", str(out), "--method",
           "h1", "--chunk", "96"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, JAXGRASP_CPU_DEVICES="1"))
    err = _Stderr(proc)
    assert err.wait_for("PGR h1 for chunks of 96 grasps, nc 4") is not None, err.text()
    sent = time.time()
    os.kill(proc.pid, signal.SIGINT)
    answered = err.wait_for("Ctrl-C: stopping once")
    time.sleep(0.3)
    os.kill(proc.pid, signal.SIGINT)
    proc.wait(timeout=60)
    ended = time.time()
    text = err.text()
    assert answered is not None and answered - sent < 2.0, text
    assert proc.returncode == 130 and ended - sent < 20, text
    assert "to score the rest, run the same command with --resume" in text, text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
    got = scoring.read_results(out)  # whole: what it holds is committed
    assert len(got["index"]) % 96 == 0 and np.all(got["status"] >= 0)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_cli_end_to_end_kill_and_resume(tmp_path):
    big = tmp_path / "big.h5"
    rc, err = _run_main("example-db", big, "--n", 3000, "--nc-min", 3, "--nc-max", 4, "--seed", 2)
    assert rc == 0, err
    out = tmp_path / "pcr.h5"
    env = dict(os.environ, JAXGRASP_CPU_DEVICES="1")
    proc = subprocess.Popen([sys.executable, "-m", "jaxgrasp", "score", str(big), "--out",
                             str(out), "--method", "pcr", "--chunk", "8", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    done = 0
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        try:
            with h5py.File(out, "r", locking=False) as f:
                done = int(f["committed"][()].sum())
        except (OSError, KeyError):
            pass
        if done >= 3:
            proc.send_signal(signal.SIGKILL)  # mid-run, possibly mid-chunk
            break
        time.sleep(0.02)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    killed = scoring.read_results(out)  # still readable: the committed chunks
    n_killed = len(killed["index"])
    assert 3 * 8 <= n_killed < 3000 and np.all(np.isfinite(killed["value"]))
    # the resume, the other formats and the plot run the command's main in this process, so
    # they share compiled programs; only the killed run needs a process of its own
    rc, err = _run_main("score", big, "--out", out, "--method", "pcr", "--chunk", 8, "--resume",
                        "--quiet")
    assert rc == 0, err
    resumed = _check_resumed(out, big, killed, every=97)
    # CSV output, then the plot
    csv = tmp_path / "pcr.csv"
    rc, err = _run_main("score", big, "--out", csv, "--method", "pcr", "--chunk", 512, "--quiet")
    assert rc == 0, err
    # other chunk size and device count: the same values to rounding
    np.testing.assert_allclose(scoring.read_results(csv)["value"], resumed["value"], rtol=1e-11)
    assert not (tmp_path / "pcr.csv.ckpt.h5").exists()
    if importlib.util.find_spec("pyarrow") is not None:
        pq = tmp_path / "pcr.parquet"
        rc, err = _run_main("score", big, "--out", pq, "--method", "pcr", "--chunk", 512,
                            "--quiet")
        assert rc == 0, err
        got = scoring.read_results(pq)
        np.testing.assert_array_equal(got["value"], scoring.read_results(csv)["value"])
        assert got["states"][0] == scoring.read_results(csv)["states"][0]
    rc, err = _run_main("plot", out, csv, "--labels", "h5", "csv", "--out", tmp_path / "fig.png")
    assert rc == 0, err
    assert (tmp_path / "fig.png").stat().st_size > 10_000


@pytest.mark.parametrize("args,message", [
    (["score", "{missing}", "--out", "{tmp}/o.h5"], "no such file"),
    (["score", "{junk}", "--out", "{tmp}/o.h5"], "not a readable"),
    (["score", "{db}", "--out", "{tmp}/o.txt"], "expected a .h5, .csv or .parquet"),
    (["score", "{db}", "--out", "{tmp}/o.h5", "--method", "nope"], "invalid choice"),
    (["scoer", "{db}", "--out", "{tmp}/o.h5"], "unknown command 'scoer' (expected one of "
     "demo, score, merge, example-db, plot, bench, cache, or demo options); did you mean 'score'?"),
    (["nonsense"], "unknown command 'nonsense'"),
])
def test_cli_errors(example, tmp_path, args, message):
    (tmp_path / "junk.h5").write_text("junk")
    fill = dict(missing=tmp_path / "none.h5", junk=tmp_path / "junk.h5", db=example,
                tmp=tmp_path)
    r = _cli(*[a.format(**fill) for a in args], timeout=120)
    assert r.returncode == 2 and message in r.stderr, r.stderr


@pytest.mark.timeout(600)
def test_cli_demo_table_json_and_figure(tmp_path):
    import json

    fig = tmp_path / "demo.png"
    r = _cli("demo", "--nc", 3, "--json", "--figure", fig)
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    assert [x["measure"] for x in rows] == ["PCR", "PGR exact", "PGR h1", "PGR h2 (h=3)"]
    assert all(round(x["value"], 4) == 24.7509 and x["status"] == "CONVERGED" for x in rows)
    assert fig.stat().st_size > 5_000


def test_known_hand_database_of_joint_angles_and_contacts(tmp_path):
    hand = hands.paradigmatic()
    q = np.stack([np.asarray(hand.q0), np.asarray(hand.q0) + 0.05])
    refs = [hands.reference_contacts(4), hands.reference_contacts(3)]
    contacts = np.zeros((2, 4, 3))
    mask = np.zeros((2, 4), bool)
    for i, c in enumerate(refs):
        contacts[i, :len(c)] = c
        mask[i, :len(c)] = True
    contacts[1, 3] = [9, 9, 0.5]  # padding may hold anything
    db.write(tmp_path / "k.h5", dict(q=q, contacts=contacts, mask=mask), hand="paradigmatic",
             synergies=2)
    d = db.read(tmp_path / "k.h5")
    assert d.nz == 2
    g = d.grasps()
    for i, c in enumerate(refs):
        ref = hand.grasp(c, q=q[i], synergies=2)
        k = len(c)
        np.testing.assert_allclose(g.points[i, :k], ref.points, atol=1e-12)
        np.testing.assert_allclose(g.J[i, :3 * k], ref.J, atol=1e-12)
        np.testing.assert_allclose(g.normals[i, :k], ref.normals, atol=1e-12)
    with pytest.raises(db.LayoutError, match="attribute 'hand'"):
        db.write(tmp_path / "bad.h5", dict(q=q, contacts=contacts, mask=mask), hand="other")


def _run_main(*args):
    """``jaxgrasp ARGS`` in this process: its exit code and stderr. The tests that need the
    command's own process (a signal, a kill, the process settings) run it with ``_cli``."""
    rc, _, err = _run_main_out(*args)
    return rc, err


def _run_main_out(*args):
    """``jaxgrasp ARGS`` in this process: its exit code, stdout and stderr."""
    import contextlib
    import io

    from jaxgrasp._cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = main([str(a) for a in args])
        except SystemExit as done:  # argparse: --help, usage errors
            rc = done.code
    return rc, out.getvalue(), err.getvalue()


def test_cli_refuses_bad_input_before_writing_anything(example, tmp_path):
    out = tmp_path / "r.h5"
    for bad, words in ((("--mu", -1), "--mu: expected a friction coefficient > 0"),
                       (("--fmin", 5, "--fmax", 2), "--fmax: expected a maximum force > fmin"),
                       (("--k", 0), "--k: expected a barrier margin > 0"),
                       (("--chunk", 0), "--chunk: expected a positive integer, got 0"),
                       (("--mu", "inf"), "--mu: expected a friction coefficient > 0, got inf"),
                       (("--devices", 99), "--devices: expected an integer in [1, "),
                       (("--method", "h2", "--h", 9), "--h: expected an integer in [1, nc=5]"),
                       (("--resume", "--overwrite"), "--resume, --overwrite: expected at most "
                                                     "one"),
                       (("--out", tmp_path / "r.txt"), "expected a .h5, .csv or .parquet"),
                       # the folder the user named, not a temporary file in it
                       (("--out", tmp_path / "nodir" / "r2.h5"),
                        f"--out: no folder {tmp_path / 'nodir'} for r2.h5 (expected an "
                        "existing folder)")):
        args = ("score", example, "--out", out, *bad)
        rc, err = _run_main(*args)
        assert rc == 2 and err.count("\n") == 1 and words in err, err
        assert list(tmp_path.iterdir()) == [], bad  # nothing written
    rc, err = _run_main("score", tmp_path / "none.h5", "--out", out)
    assert rc == 2 and err.strip() == \
        f"jaxgrasp: error: database: no such file: {tmp_path / 'none.h5'}"
    rc, err = _run_main("example-db", tmp_path / "db.txt")
    assert rc == 2 and "expected a database path ending in .h5" in err
    rc, err = _run_main("example-db", tmp_path / "nodir" / "db.h5")
    assert rc == 2 and f"no folder {tmp_path / 'nodir'} for db.h5" in err, err
    rc, err = _run_main("plot", example, "--out", tmp_path / "f.png")
    assert rc == 2 and err.count("\n") == 1 and "not a results file" in err, err
    rc, err = _run_main("plot", tmp_path / "none.h5", "--out", tmp_path / "f.png")
    assert rc == 2 and "no such file" in err
    assert list(tmp_path.iterdir()) == []
    # no command: the demo's options go to the demo (refused here before any computation)
    rc, err = _run_main("--nc", 7)
    assert rc == 2 and "nc" in err and "invalid choice" not in err, err


@pytest.mark.timeout(600)
def test_cli_words_status_names_and_real_states(example, tmp_path):
    out = tmp_path / "r.h5"
    rc, err = _run_main("score", example, "--out", out, "--method", "h2", "--resume", "--quiet")
    assert rc == 0 and "starting a fresh run" in err, err
    summary = json.loads(err.strip().splitlines()[-1], parse_constant=_refuse)
    # one chunk: no steady rate (strict JSON), and why
    assert summary["steady_grasps_per_s"] is None and summary["chunks_scored"] == 1
    assert summary["steady_grasps_per_s_missing"].startswith("1 chunk scored in this run; "
                                                             "a steady rate needs 3")
    rc, err = _run_main("score", example, "--out", out, "--method", "h2")
    assert rc == 2 and "pass --resume to continue it or --overwrite" in err, err
    rc, err = _run_main("score", example, "--out", out, "--method", "pcr", "--resume")
    assert rc == 2 and "pass --overwrite" in err and "=True" not in err, err
    csv_out = tmp_path / "r.csv"
    rc, err = _run_main("score", example, "--out", csv_out, "--method", "h2", "--quiet")
    assert rc == 0, err
    with open(csv_out, newline="") as f:
        rows = list(csv.DictReader(f))
    d = db.read(example)
    for i, row in enumerate(rows):
        assert row["status_name"] == jaxgrasp.Status(int(row["status"])).name
        assert len(row["states"]) == int(d.mask[i].sum())  # no padding digits
    h5 = scoring.read_results(out)
    np.testing.assert_array_equal(h5["states"] != 0, d.mask)  # 0: padding in the HDF5 file


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_small_database_is_one_small_chunk_that_says_what_it_compiles(tmp_path):
    # 3 grasps: one chunk of 8 (a chunk of 1024 computed 1021 copies on every run)
    hand = hands.paradigmatic()
    gs = [hand.grasp(hands.reference_contacts(nc)) for nc in (3, 4, 3)]
    path = db.write(tmp_path / "small.h5", db.from_grasps(gs))
    out = tmp_path / "r.csv"
    opts = ("score", path, "--out", out, "--mu", 1, "--fmin", 0.1, "--fmax", 30)
    rc, stdout, err = _run_main_out(*opts)
    assert rc == 0, err
    summary = json.loads(stdout)
    assert summary["chunk"] == scoring.chunk_for(1024, 3) == 8 and summary["complete"]
    # what the first chunk compiles, and how long it took, before the bar
    assert re.search(r"PGR exact for chunks of 8 grasps, nc 4 \((compiled on the first run "
                     r"only|compiling)\) \.\.\. \d+\.\d s \(\d+ programs compiled", err), err
    got = scoring.read_results(out)
    params = jaxgrasp.QualityParams(mu=1.0, fmin=0.1, fmax=30.0)
    for i, g in enumerate(gs):  # each grasp's own result
        r = jaxgrasp.pgr(g, params)
        np.testing.assert_allclose(got["value"][i], float(r.value), rtol=1e-12)
        assert got["states"][i] == "".join(map(str, r.states.tolist()))
    rc, stdout, err = _run_main_out(*opts, "--overwrite")  # nothing to compile again
    assert rc == 0 and " s (0 programs compiled" in err, err
    np.testing.assert_array_equal(scoring.read_results(out)["value"], got["value"])


@pytest.mark.timeout(600)
def test_rows_without_states_or_counts_are_left_empty(tmp_path):
    hand = hands.paradigmatic()
    good = hand.grasp(hands.reference_contacts(3))
    grasps = [good, good.replace(points=good.points.at[0, 0].set(np.nan)),  # NONFINITE
              good.replace(normals=good.normals.at[1].set(0.0)),  # INVALID
              hand.grasp(hands.reference_contacts(3)[:2])]  # rank < 6: INFEASIBLE
    path = db.write(tmp_path / "bad.h5", db.from_grasps(grasps))
    names = ["CONVERGED", "NONFINITE", "INVALID", "INFEASIBLE"]
    for out in (tmp_path / "r.csv", tmp_path / "r.h5"):
        with pytest.warns(UserWarning, match="invalid values"):
            scoring.score(path, out, method="exact", progress=False)
        got = scoring.read_results(out)
        assert [jaxgrasp.Status(int(s)).name for s in got["status"]] == names
        if out.suffix == ".csv":
            with open(out, newline="") as f:
                rows = list(csv.DictReader(f))
            assert [r["states"] for r in rows] == ["111", "", "", ""]  # not stand-ins
            assert [r["n_configurations"] for r in rows] == ["27", "", "", "9"]
            assert [r["n_solved"] != "" for r in rows] == [True, False, False, True]
        else:
            assert np.all(got["states"][1:] == 0) and np.all(got["states"][0, :3] == 1)
            np.testing.assert_array_equal(got["n_configurations"], [27, 0, 0, 9])


def test_what_the_library_writes_it_reads(tmp_path):
    # object_id as Python strings (an object array, as pandas gives them): an NPZ file that
    # score reads without pickling
    arrays = db.from_grasps([hands.paradigmatic().grasp(hands.reference_contacts(3))] * 2)
    arrays["object_id"] = np.array(["mug", "bottle"], dtype=object)
    path = db.write(tmp_path / "x.npz", arrays)
    np.testing.assert_array_equal(db.read(path).object_id, ["mug", "bottle"])
    rc, err = _run_main("score", path, "--out", tmp_path / "r.csv", "--method", "pcr", "--quiet")
    assert rc == 0, err
    np.testing.assert_array_equal(scoring.read_results(tmp_path / "r.csv")["object_id"],
                                  ["mug", "bottle"])
    with pytest.raises(db.LayoutError, match="dataset 'object_id': expected numbers or "
                                             "strings, got an object of type dict"):
        db.write(tmp_path / "y.npz", dict(arrays, object_id=np.array([{}, {}], dtype=object)))


def test_help_names_every_default():
    for command, options in (("demo", ("--synergies", "--h", "--eta", "--mu", "--fmin",
                                       "--fmax", "--k")),
                             ("example-db", ("--n", "--nc-min", "--nc-max", "--synergies",
                                             "--seed")),
                             ("score", ("--method", "--h", "--chunk", "--mu"))):
        rc, text, _ = _run_main_out(command, "--help")
        assert rc == 0
        text = " ".join(text.split())  # argparse wraps the lines
        for option in options:
            helpline = text.split(f" {option} ")[-1].split(" --")[0]
            assert "default" in helpline, (command, option, helpline)


def _refuse(token):
    raise AssertionError(f"not strict JSON: {token}")


def test_bench_passes_its_options_to_the_suite(tmp_path, monkeypatch):
    rc, _ = _run_main("bench", "--help")
    assert rc == 0
    import importlib

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        suite = importlib.import_module("run")
    finally:
        sys.path.pop(0)
    monkeypatch.chdir(tmp_path)
    first, second = suite.new_results_folder(), suite.new_results_folder()
    # a new folder each time, in the working directory: committed results are never replaced
    assert first != second and first.parent == second.parent == tmp_path
    assert first.name.startswith("bench-") and first.is_dir()
