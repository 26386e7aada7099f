"""Several processes (jax.distributed) each scoring its shard equal one process scoring all."""

import os
import pathlib
import socket
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import hands

ROOT = pathlib.Path(__file__).resolve().parents[1]

_WORKER = r"""
import sys
import jax
pid, port, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                           process_id=pid)
import jax.numpy as jnp, numpy as np
import jaxgrasp
from jaxgrasp import hands
jaxgrasp.setup()
n = 7
g = hands.paradigmatic().grasp(hands.reference_contacts(4))
gb = g.broadcast(n)
gb = gb.replace(J=gb.J * (1 + 0.05 * jnp.arange(n, dtype=jnp.float64))[:, None, None])
part = jax.tree_util.tree_map(lambda x: x[jaxgrasp.process_shard(n)], gb)
np.save(out, np.asarray(jaxgrasp.pcr(part).value))
jax.distributed.shutdown()
"""


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("n,count", [(10, 3), (7, 2), (2, 4), (0, 2)])
def test_process_shard_partitions(n, count):
    parts = [jaxgrasp.process_shard(n, i, count) for i in range(count)]
    assert sum((list(range(n))[p] for p in parts), []) == list(range(n))
    sizes = [p.stop - p.start for p in parts]
    assert max(sizes) - min(sizes) <= 1


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    port = str(_free_port())
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    procs = [subprocess.Popen([sys.executable, "-c", _WORKER, str(i), port,
                               str(tmp_path / f"part{i}.npy")], env=env, cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    for p in procs:
        try:
            _, err = p.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        assert p.returncode == 0, err[-2000:]
    got = np.concatenate([np.load(tmp_path / f"part{i}.npy") for i in range(2)])
    n = 7
    g = hands.paradigmatic().grasp(hands.reference_contacts(4))
    gb = g.broadcast(n)
    gb = gb.replace(J=gb.J * (1 + 0.05 * jnp.arange(n, dtype=jnp.float64))[:, None, None])
    want = np.asarray(jaxgrasp.pcr(gb).value)
    np.testing.assert_allclose(got, want, rtol=1e-10)
