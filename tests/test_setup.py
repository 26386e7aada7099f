"""Importing jaxgrasp changes nothing in the process; ``jaxgrasp.setup()`` applies its settings."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp._setup import xla_flags

ROOT = pathlib.Path(__file__).resolve().parent.parent

_FRESH = textwrap.dedent("""
    import os, sys
    import numpy as np
    import jaxgrasp, jax
    from jax._src import xla_bridge
    assert os.environ.get("XLA_FLAGS") is None, os.environ.get("XLA_FLAGS")
    assert not jax.config.jax_enable_x64
    assert not xla_bridge.backends_are_initialized()
    try:
        jaxgrasp.make_grasp(np.eye(3), -np.eye(3), np.eye(9), np.ones((9, 1)))
    except RuntimeError as err:
        assert "jaxgrasp.setup()" in str(err), err
    else:
        raise AssertionError("make_grasp ran without float64")
    jaxgrasp.setup(cpu_devices=2)
    assert not xla_bridge.backends_are_initialized()
    flags = os.environ["XLA_FLAGS"]
    for flag in ("--xla_cpu_enable_concurrency_optimized_scheduler=false",
                 "--xla_cpu_use_fusion_emitters=false",
                 "--xla_force_host_platform_device_count=2"):
        assert flag in flags, flags
    assert jax.config.jax_enable_x64 and len(jax.devices("cpu")) == 2
    g = jaxgrasp.make_grasp(np.eye(3), -np.eye(3), np.eye(9), np.ones((9, 1)))
    assert g.points.dtype == np.float64
    jaxgrasp.setup(cpu_devices=2)  # again: nothing changes, no warning
    print("ok")
""")


def test_import_changes_nothing_and_setup_configures():
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    r = subprocess.run([sys.executable, "-W", "error", "-c", _FRESH], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "ok"


_PARAMS_BEFORE_SETUP = textwrap.dedent("""
    import jax
    import jaxgrasp
    assert not jax.config.jax_enable_x64
    try:
        jaxgrasp.QualityParams(mu=0.8)
    except TypeError as err:
        print(err)
    else:
        raise AssertionError("QualityParams made float32 parameters")
""")


def test_params_before_setup_say_to_call_setup():
    # a plain number is float32 only because float64 is off: the message gives that fix
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    r = subprocess.run([sys.executable, "-W", "error", "-c", _PARAMS_BEFORE_SETUP], env=env,
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    msg = r.stdout.strip()
    assert msg.startswith("mu: got dtype float32"), msg
    assert "call jaxgrasp.setup() once at the start of the program" in msg, msg


def test_float32_params_after_setup_named():
    # float64 is on here: a float32 array is the caller's, and setup() is not the fix
    with pytest.raises(TypeError, match=r"^fmax: got dtype float32; .*pass float64") as err:
        jaxgrasp.QualityParams(fmax=np.float32(30.0))
    assert "setup()" not in str(err.value)


def test_late_setup_warns():
    # this process's backend runs already (conftest's setup, then arrays): a setup that would
    # add flags warns that they cannot apply
    jax.numpy.zeros(1).block_until_ready()
    saved = os.environ["XLA_FLAGS"]
    os.environ["XLA_FLAGS"] = ""
    try:
        with pytest.warns(RuntimeWarning, match="before creating any JAX array"):
            jaxgrasp.setup()
    finally:
        os.environ["XLA_FLAGS"] = saved


def test_flags_the_user_set_are_kept():
    flags = xla_flags("--xla_force_host_platform_device_count=3", 8)
    assert "--xla_force_host_platform_device_count=3" in flags and "=8" not in flags
    assert "--xla_cpu_use_fusion_emitters=false" in flags
    assert xla_flags(flags, 5) == flags


def test_this_process_is_set_up():
    assert jax.config.jax_enable_x64
    for flag in ("--xla_cpu_enable_concurrency_optimized_scheduler=false",
                 "--xla_force_host_platform_device_count=",
                 "--xla_cpu_use_fusion_emitters=false"):
        assert flag in os.environ["XLA_FLAGS"]


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_bad_cpu_devices_named(bad):
    with pytest.raises((ValueError, TypeError), match="cpu_devices"):
        jaxgrasp.setup(cpu_devices=bad)
