"""The persistent compilation cache: where it lives, how it is switched off, that it is hit."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import textwrap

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
    stored = {p.name: p.stat().st_size for p in (folder / "programs").iterdir()}
    print(json.dumps(dict(folder=str(folder), value=value, value2=value2,
                          programs=seen.programs, loaded=seen.loaded, compiled=seen.compiled,
                          stored=stored, traced=traced)))
""")


def _run(env):
    r = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _files(folder):
    return {p.relative_to(folder) for p in pathlib.Path(folder).rglob("*") if p.is_file()}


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

    # a damaged stored program is dropped; the next process compiles it from JAX's cache
    # and does not store that copy (a program read from JAX's cache serializes incomplete)
    for name in names:
        (pathlib.Path(first["folder"]) / "programs" / name).write_bytes(b"not a program")
    third = _run(env)
    assert (third["value"], third["value2"]) == (first["value"], first["value2"])
    assert third["compiled"] == 0 and third["stored"] == {}
    assert "quality_batched" in third["traced"]
    fourth = _run(env)
    assert fourth["value"] == first["value"] and fourth["compiled"] == 0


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
