"""The persistent compilation cache: where it lives, how it is switched off, that it is hit."""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import pickle
import stat
import subprocess
import sys
import textwrap
import time

import jax
import pytest

import jaxgrasp
from jaxgrasp._cache import ENV_VAR, cache_directory, cache_root, installed_versions, version_key

KEY = version_key(*installed_versions())


def test_key_changes_with_each_version():
    base = ("0.1.0", "0.10.2", "0.10.2")
    keys = {version_key(*base)}
    for i in range(3):
        changed = list(base)
        changed[i] = "0.1.1" if i == 0 else "0.10.3"
        keys.add(version_key(*changed))
    assert len(keys) == 4
    assert KEY == version_key(jaxgrasp.__version__, jax.__version__,
                              __import__("jaxlib").__version__)


def test_default_folder_follows_xdg_and_home(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_root({}) == tmp_path / "home" / ".cache" / "jaxgrasp"
    assert cache_root({"XDG_CACHE_HOME": str(tmp_path / "xdg")}) == tmp_path / "xdg" / "jaxgrasp"
    # a relative XDG_CACHE_HOME is ignored (XDG base directory spec)
    assert cache_root({"XDG_CACHE_HOME": "rel"}) == tmp_path / "home" / ".cache" / "jaxgrasp"
    assert cache_directory(environ={}) == tmp_path / "home" / ".cache" / "jaxgrasp" / KEY


def test_env_var_relocates_and_disables(tmp_path):
    env = {ENV_VAR: str(tmp_path / "elsewhere"), "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    assert cache_directory(environ=env) == tmp_path / "elsewhere" / KEY
    for off in ("off", "OFF", "0", "", "  "):
        assert cache_directory(environ={ENV_VAR: off}) is None
    # an explicit folder in code wins over the environment
    assert cache_directory(tmp_path / "mine", environ={ENV_VAR: "off"}) == tmp_path / "mine" / KEY


def test_disabled_cache_changes_no_setting(monkeypatch):
    monkeypatch.setenv(ENV_VAR, "off")
    before = jax.config.jax_compilation_cache_dir
    assert jaxgrasp.enable_compilation_cache() is None
    assert jax.config.jax_compilation_cache_dir == before


_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    import jax.monitoring
    import jaxgrasp
    from jaxgrasp._cache import count_compilations

    jaxgrasp.setup(cpu_devices=2)
    folder = jaxgrasp.enable_compilation_cache()
    traced = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda e, d, **kw: traced.append(str(kw.get("fun_name")))
        if e.endswith("jaxpr_trace_duration") else None)
    with count_compilations() as seen:
        rng = np.random.default_rng(0)
        points = rng.normal(size=(2, 3, 3))
        normals = -points / np.linalg.norm(points, axis=2, keepdims=True)
        grasp = jaxgrasp.make_grasp(points, normals, rng.normal(size=(2, 9, 6)),
                                    rng.normal(size=(2, 6, 2)))
        # a PCR on one device and a batch's on two: two programs
        value = float(jaxgrasp.pcr(grasp, devices=1).value[0])
        value2 = jaxgrasp.pcr(grasp, devices=2).value.tolist()
    stored = {p.name: p.stat().st_size for p in (folder / "programs").glob("*.pkl")
              if not p.name.startswith(".")} if folder is not None else None
    print(json.dumps(dict(folder=str(folder), value=value, value2=value2,
                          programs=seen.programs, loaded=seen.loaded, compiled=seen.compiled,
                          stored=stored, traced=traced)))
""")


def _run(env):
    r = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    return dict(json.loads(r.stdout.strip().splitlines()[-1]), stderr=r.stderr)


class _Planted:
    """A pickle whose loading runs code: it creates the folder ``marker``."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.mkdir, (self.marker,)


def _planted_blob(marker) -> bytes:
    """A planted program file, checked to run code when loaded (then undone)."""
    blob = pickle.dumps(_Planted(str(marker)))
    pickle.loads(blob)
    assert marker.is_dir()  # loading it does run code
    marker.rmdir()
    return blob


def _files(folder):
    return {p.relative_to(folder) for p in pathlib.Path(folder).rglob("*") if p.is_file()}


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_second_process_compiles_nothing(tmp_path):
    env = dict(os.environ, **{ENV_VAR: str(tmp_path / "cache")})
    first = _run(env)
    assert first["folder"] == str(tmp_path / "cache" / KEY)
    assert first["compiled"] > 0 and first["loaded"] == 0
    written = _files(first["folder"])
    assert len(written) >= first["compiled"]  # every program was written, small ones too
    # one device or two: the same PCR (to the last bits: the programs differ)
    assert abs(first["value2"][0] - first["value"]) <= 1e-12 * abs(first["value"])
    assert "quality_batched" in first["traced"]
    second = _run(env)
    assert (second["value"], second["value2"]) == (first["value"], first["value2"])
    assert second["programs"] > 0 and second["compiled"] == 0, second
    assert second["loaded"] == second["programs"]
    assert _files(second["folder"]) == written
    # the PCR's programs, on one device and on two, are stored whole: read back without
    # tracing (or lowering, or compiling)
    names = sorted(first["stored"])
    assert len(names) == 2 and all(n.startswith("quality_batched-") for n in names)
    assert second["stored"] == first["stored"]
    assert "quality_batched" not in second["traced"], second["traced"]

    # a damaged stored program gives the same values and is replaced in the same call by
    # one compiled afresh (not read from JAX's cache, which serializes incomplete): the
    # next process loads it, tracing and compiling nothing
    programs = pathlib.Path(first["folder"]) / "programs"
    for name in names:
        (programs / name).write_bytes(b"not a program")
    third = _run(env)
    assert (third["value"], third["value2"]) == (first["value"], first["value2"])
    assert sorted(third["stored"]) == names
    assert all(size > len(b"not a program") for size in third["stored"].values())
    assert third["compiled"] >= 2 and "quality_batched" in third["traced"]
    assert all(stat.S_IMODE((programs / n).stat().st_mode) == 0o600 for n in names)
    fourth = _run(env)
    assert (fourth["value"], fourth["value2"]) == (first["value"], first["value2"])
    assert fourth["compiled"] == 0 and fourth["loaded"] == fourth["programs"] > 0
    assert "quality_batched" not in fourth["traced"], fourth["traced"]

    # a folder others can write, with planted program files whose loading would run code:
    # the same values, nothing run, nothing written there, JAX's cache not used there
    # either, and one message naming the folder and the fix
    marker = tmp_path / "planted-code-ran"
    blob = _planted_blob(marker)
    for name in names:
        (programs / name).write_bytes(blob)
    programs.chmod(0o777)
    fifth = _run(env)
    assert (fifth["value"], fifth["value2"]) == (first["value"], first["value2"])
    assert not marker.exists()
    assert fifth["stored"] is None and fifth["loaded"] == 0 and fifth["compiled"] > 0
    assert all((programs / n).read_bytes() == blob for n in names)
    assert fifth["stderr"].count("compilation cache: not using") == 1, fifth["stderr"]
    assert f"not using {programs}: it is writable by group and others" in fifth["stderr"]
    assert f"chmod go-w {programs}" in fifth["stderr"]


def test_stored_program_key():
    """Shapes and static arguments pick the program; traced inputs or inputs placed on
    another device never use a stored one."""
    from jaxgrasp._cache import _program_key

    fn = jax.jit(lambda x, n: x * n, static_argnames="n")
    x = jax.numpy.ones(3)
    key = _program_key(fn, (x,), dict(n=2))
    assert key == _program_key(fn, (jax.numpy.zeros(3),), dict(n=2))
    assert key != _program_key(fn, (x,), dict(n=3))
    assert key != _program_key(fn, (jax.numpy.ones(4),), dict(n=2))
    assert key != _program_key(fn, (jax.numpy.ones(3, int),), dict(n=2))
    seen = []
    jax.vmap(lambda y: seen.append(_program_key(fn, (y,), dict(n=2))) or y)(x[:, None])
    assert seen == [None]
    if len(jax.local_devices()) > 1:
        assert _program_key(fn, (jax.device_put(x, jax.local_devices()[1]),), dict(n=2)) is None


@pytest.mark.timeout(300)
def test_cli_uses_the_cache_and_env_var_switches_it_off(tmp_path):
    def example_db(name, cache):
        env = dict(os.environ, **{ENV_VAR: cache})
        r = subprocess.run([sys.executable, "-m", "jaxgrasp", "example-db",
                            str(tmp_path / name), "--n", "2"],
                           capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
        assert r.returncode == 0, r.stderr

    example_db("a.npz", str(tmp_path / "cache"))
    assert _files(tmp_path / "cache" / KEY)
    example_db("b.npz", "off")
    assert not (tmp_path / "off").exists()


# --- the file logic, without compiling anything -------------------------------------------

from jaxgrasp import _cache  # noqa: E402


def _private_tree(tmp_path):
    """A cache root with this version's folders, as enable_compilation_cache makes them."""
    root = tmp_path / "root"
    programs = root / KEY / "programs"
    _cache._make_private_dirs(root, programs)
    return root, programs


def test_folders_and_files_are_private(tmp_path):
    root, programs = _private_tree(tmp_path)
    for folder in (root, root / KEY, programs):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    store = _cache.ProgramStore(root, programs, 10**6)
    assert _cache.write_program_file(store, "p-1.pkl", b"x" * 10)
    assert stat.S_IMODE((programs / "p-1.pkl").stat().st_mode) == 0o600
    assert _cache.trust_problem(programs / "p-1.pkl", root) is None


def test_trust_check_names_the_folder_and_the_fix(tmp_path):
    root, programs = _private_tree(tmp_path)
    assert _cache.trust_problem(programs, root) is None
    for folder, mode, who in ((programs, 0o777, "group and others"), (root, 0o770, "group"),
                              (root / KEY, 0o702, "others")):
        folder.chmod(mode)
        problem = _cache.trust_problem(programs, root)
        assert problem.path == folder
        assert problem.reason == f"it is writable by {who} (mode {mode:04o})"
        assert f"chmod go-w {folder}" in problem.fix
        folder.chmod(0o700)
    assert _cache.trust_problem(programs, root) is None
    if os.geteuid() == 0:  # another owner: root can give the folder away
        os.chown(root / KEY, 4242, -1)
        problem = _cache.trust_problem(programs, root)
        assert problem.path == root / KEY
        assert problem.reason == f"it belongs to uid 4242, not to this user (uid {os.geteuid()})"
        assert _cache.ENV_VAR in problem.fix


def test_planted_program_is_never_read(tmp_path, capsys):
    """Nothing in a folder or file others could write is read (so nothing runs), and one
    message per folder says why."""
    root, programs = _private_tree(tmp_path)
    marker = tmp_path / "planted-code-ran"
    blob = _planted_blob(marker)
    planted = programs / "quality_batched-0.pkl"
    planted.write_bytes(blob)
    planted.chmod(0o600)
    assert _cache.read_trusted(planted, root) == blob  # trusted: read (not loaded here)
    programs.chmod(0o777)
    for _ in range(2):
        assert _cache.read_trusted(planted, root) == "untrusted"
        assert _cache._read_program(_cache.ProgramStore(root, programs, 10**6),
                                    planted.name) == (None, "untrusted")
    assert not marker.exists()
    err = capsys.readouterr().err
    assert err.count("compilation cache: not using") == 1
    assert f"not using {programs}: it is writable by group and others (mode 0777)" in err
    programs.chmod(0o700)
    root2, programs2 = _private_tree(tmp_path / "2")
    planted2 = programs2 / planted.name
    planted2.write_bytes(blob)
    planted2.chmod(0o622)  # the folders are private, the file writable by others
    assert _cache.read_trusted(planted2, root2) == "untrusted"
    assert f"not using {planted2}: it is writable by group and others" in capsys.readouterr().err
    planted.unlink()
    planted.symlink_to(tmp_path / "elsewhere.pkl")  # a link is never followed
    (tmp_path / "elsewhere.pkl").write_bytes(blob)
    assert _cache.read_trusted(planted, root) == "untrusted"
    assert _cache.read_trusted(programs / "absent.pkl", root) == "absent"
    # a write into an untrusted folder writes nothing
    programs.chmod(0o777)
    store = _cache.ProgramStore(root, programs, 10**6)
    assert not _cache.write_program_file(store, "new-1.pkl", b"program")
    assert not (programs / "new-1.pkl").exists()
    assert not marker.exists()


def test_untrusted_root_changes_no_setting(tmp_path, capsys):
    root = tmp_path / "shared"
    root.mkdir(mode=0o700)
    root.chmod(0o777)  # a shared /tmp-like folder
    before = (jax.config.jax_compilation_cache_dir, _cache._store)
    assert jaxgrasp.enable_compilation_cache(root) is None
    assert (jax.config.jax_compilation_cache_dir, _cache._store) == before
    err = capsys.readouterr().err
    assert f"not using {root}: it is writable by group and others (mode 0777)" in err
    assert not any(root.rglob("*.pkl"))


_WRITER = textwrap.dedent("""
    import hashlib, pathlib, pickle, sys, time
    from jaxgrasp import _cache

    root, programs, who, rounds = sys.argv[1:5]
    store = _cache.ProgramStore(pathlib.Path(root), pathlib.Path(programs), 10**9)
    print("start", flush=True)
    for i in range(int(rounds)):
        body = bytes([int(who)]) * (2**21 + i)
        blob = pickle.dumps((hashlib.sha256(body).hexdigest(), body))
        _cache.write_program_file(store, "same-1.pkl", blob, replace=True)
    print("done", time.monotonic(), flush=True)
""")


def _writer(root, programs, who, rounds):
    return subprocess.Popen([sys.executable, "-c", _WRITER, str(root), str(programs), str(who),
                             str(rounds)], stdout=subprocess.PIPE, text=True)


def _whole(data) -> bool:
    digest, body = pickle.loads(data)
    return hashlib.sha256(body).hexdigest() == digest


@pytest.mark.timeout(300)
def test_writes_are_whole_and_locked(tmp_path):
    """Two processes storing one program at once leave a whole file, never a temporary
    one, and a reader never sees a part; a writer waits for the lock."""
    root, programs = _private_tree(tmp_path)
    store = _cache.ProgramStore(root, programs, 10**9)
    with _cache._locked(store):
        blocked = _writer(root, programs, 1, 1)
        assert blocked.stdout.readline() == "start\n"
        time.sleep(1.0)
        assert not (programs / "same-1.pkl").exists()  # waiting for the lock
        released = time.monotonic()
    out, _ = blocked.communicate(timeout=120)
    assert float(out.split()[-1]) >= released
    assert _whole((programs / "same-1.pkl").read_bytes())

    writers = [_writer(root, programs, who, 15) for who in (2, 3)]
    reads = 0
    while any(w.poll() is None for w in writers):
        data = _cache.read_trusted(programs / "same-1.pkl", root)
        assert _whole(data)
        reads += 1
    assert all(w.communicate(timeout=120) and w.returncode == 0 for w in writers)
    assert reads > 0
    assert _whole((programs / "same-1.pkl").read_bytes())
    assert sorted(p.name for p in programs.iterdir()) == [".lock", "same-1.pkl"]


def _fake_file(path, size, used_s):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * size)
    os.utime(path, (used_s, used_s))
    return path


def test_cap_evicts_least_recently_used_first(tmp_path):
    root, programs = _private_tree(tmp_path)
    other = root / "jaxgrasp-0.0.1_jax-0.4.0_jaxlib-0.4.0"
    files = {  # name: (path, last use)
        "old version": _fake_file(other / "jit_f-1-cache", 100, 1_000),
        "jax entry": _fake_file(root / KEY / "jit_g-2-cache", 100, 2_000),
        "program a": _fake_file(programs / "a-1.pkl", 100, 3_000),
        "program b": _fake_file(programs / "b-1.pkl", 100, 5_000),
        "program c": _fake_file(programs / "c-1.pkl", 100, 4_000),
    }
    in_progress = _fake_file(programs / ".d-1.pkl.x1.pkl", 100, time.time())  # being written
    not_ours = _fake_file(root / "notes.txt", 10**6, 0)  # under the root, not the cache's
    assert len(_cache.cache_files(root)) == 6
    # loading a program marks it used: a, the oldest program, becomes the newest
    assert _cache.read_trusted(files["program a"], root) == b"x" * 100
    removed = _cache.evict(root, 300)
    assert removed == [files["old version"], files["jax entry"], files["program c"]]
    assert sorted(p.name for p in programs.iterdir()) == [".d-1.pkl.x1.pkl", "a-1.pkl",
                                                          "b-1.pkl"]
    assert in_progress.exists() and not_ours.exists()
    assert _cache.evict(root, 300) == []
    # a write evicts too, the new file kept even when it alone exceeds the cap
    store = _cache.ProgramStore(root, programs, 150)
    assert _cache.write_program_file(store, "e-1.pkl", b"y" * 200)
    assert sorted(p.name for p in programs.iterdir()) == [".d-1.pkl.x1.pkl", ".lock",
                                                          "e-1.pkl"]
    os.utime(in_progress, (1, 1))  # left by a killed process an hour ago: removed
    assert _cache.evict(root, 250) == [in_progress]


def test_cap_from_environment():
    assert _cache.max_bytes({}) == 2 * 1024**3 == _cache.DEFAULT_MAX_BYTES
    for text, size in (("1000", 1000), (" 500MiB ", 500 * 2**20), ("2G", 2 * 2**30),
                       ("1.5GiB", 3 * 2**29), ("64kb", 65536)):
        assert _cache.max_bytes({_cache.MAX_BYTES_VAR: text}) == size
    for bad in ("abc", "-5", "0", "2 parsecs", "1e9", "GiB"):
        with pytest.raises(ValueError, match=f"{_cache.MAX_BYTES_VAR}: expected a positive "
                                             f"size in bytes.*got '{bad}'"):
            _cache.max_bytes({_cache.MAX_BYTES_VAR: bad})


def test_key_follows_the_settings_within_a_process(monkeypatch):
    """The key is read on every call: XLA_FLAGS, jax settings (global and thread-local) and
    the dtype mode change it, and it returns when they return."""
    fn = jax.jit(lambda x, n: x * n, static_argnames="n")
    x = jax.numpy.ones(3)
    key = _cache._program_key(fn, (x,), dict(n=2))
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --xla_dump_to=/x")
    flagged = _cache._program_key(fn, (x,), dict(n=2))
    monkeypatch.undo()
    assert flagged != key and _cache._program_key(fn, (x,), dict(n=2)) == key
    with jax.numpy_rank_promotion("raise"):  # thread-local
        assert _cache._program_key(fn, (x,), dict(n=2)) not in (key, flagged)
    with jax.enable_x64(False):  # the dtype mode
        assert _cache._program_key(fn, (x,), dict(n=2)) not in (key, flagged)
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        assert _cache._program_key(fn, (x,), dict(n=2)) not in (key, flagged)
    finally:
        jax.config.update("jax_disable_most_optimizations", False)
    assert _cache._program_key(fn, (x,), dict(n=2)) == key


def _cli(args, env, cwd):
    return subprocess.run([sys.executable, "-m", "jaxgrasp", *args], capture_output=True,
                          text=True, env=env, cwd=cwd, timeout=120)


@pytest.mark.timeout(300)
def test_cache_info_and_clear_commands(tmp_path):
    root = tmp_path / "cache"
    _cache._make_private_dirs(root, root / KEY / "programs")
    _fake_file(root / KEY / "programs" / "a-1.pkl", 1000, 1)
    _fake_file(root / KEY / "programs" / "b-1.pkl", 2000, 1)
    _fake_file(root / KEY / "jit_f-1-cache", 300, 1)
    _fake_file(root / "jaxgrasp-0.0.1_jax-0.4.0_jaxlib-0.4.0" / "jit_g-2-cache", 40, 1)
    _fake_file(root / "notes.txt", 5, 1)  # not the cache's: counted nowhere, never removed
    env = dict(os.environ, **{ENV_VAR: str(root), _cache.MAX_BYTES_VAR: "1MiB"})
    r = _cli(["cache", "info"], env, tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [
        f"folder: {root / KEY}",
        f"version key: {KEY}",
        "trust check: ok: every folder from the root down belongs to this user and only "
        "this user can write it",
        "stored programs: 2",
        "JAX cache entries: 1",
        "size: 3340 bytes (3.3 KiB) of at most 1048576 bytes (1.0 MiB, "
        "JAXGRASP_CACHE_MAX_BYTES), 1 folder(s) of other versions included",
    ]
    (root / KEY).chmod(0o777)
    r = _cli(["cache", "info"], env, tmp_path)
    assert r.returncode == 0, r.stderr
    assert (f"trust check: NOT TRUSTED: {root / KEY}: it is writable by group and others "
            "(mode 0777)") in r.stdout
    assert f"chmod go-w {root / KEY}" in r.stdout
    (root / KEY).chmod(0o700)

    r = _cli(["cache", "clear"], env, tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == (
        "removed 4 files (2 stored programs, 2 JAX cache files, 0 other), 3340 bytes "
        f"(3.3 KiB), in 2 versioned folder(s) of {root}")
    assert sorted(p.name for p in root.iterdir()) == ["notes.txt"]
    r = _cli(["cache", "info"], env, tmp_path)
    assert "stored programs: 0" in r.stdout
    assert "(the folder is created at the first use)" in r.stdout

    r = _cli(["cache", "info"], dict(env, **{_cache.MAX_BYTES_VAR: "lots"}), tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip() == ("jaxgrasp: error: JAXGRASP_CACHE_MAX_BYTES: expected a "
                                "positive size in bytes, such as 2147483648, 500MiB or 2GiB, "
                                "got 'lots' (to switch the cache off, set "
                                "JAXGRASP_CACHE_DIR=off)")
    r = _cli(["cache", "info"], dict(env, **{ENV_VAR: "off"}), tmp_path)
    assert r.returncode == 0 and r.stdout.startswith("compilation cache: off")


def test_key_is_the_same_in_every_process():
    """Two processes with the same settings compute the same key (nothing in it depends on
    where an object lies in memory), so the second one finds the first one's programs."""
    script = ("import jaxgrasp; jaxgrasp.setup(cpu_devices=2); "
              "from jaxgrasp import _cache; print(_cache.environment_key())")
    keys = {subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                           check=True, timeout=120).stdout for _ in range(2)}
    assert len(keys) == 1 and len(keys.pop().strip()) == 64
