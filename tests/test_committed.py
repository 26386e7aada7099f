"""Inputs committed to one device give the values of uncommitted inputs.

An array that comes out of an earlier JAX computation, or from ``jax.device_put(x, device)``,
is committed to its device: a jitted call runs where it lies, and one whose program runs on
other devices (a search shared by two CPU devices) refuses it unless the library places it.
Every public function that takes arrays is called with its arrays uncommitted, committed to
device 0 and committed to device 1, in a process with two CPU devices or more; the results
must be the same to the last bit. The compilation cache on (the test process's setting) and
off (a process of its own with two CPU devices). Scoring (``jaxgrasp.scoring``) reads its
grasps from files, so it is not among them.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

HERE = pathlib.Path(__file__).resolve().parent

#: every case of :func:`check_all` (a test fails if one is missing from a run)
CASES = ("make_grasp", "hand.grasp", "stack", "validate", "pcr", "pcr_batch", "pgr_exact",
         "pgr_h1", "pgr_h2", "pgr_batch", "pgr_smooth", "configuration_quality",
         "internal_force_basis", "measures", "optimize_synergies", "optimize_contacts")


def _cases():
    """name -> function of a placement (``put``: an array or pytree -> the same placed)."""
    import jax.numpy as jnp

    import jaxgrasp
    from jaxgrasp import design, hands, measures

    hand = hands.paradigmatic()
    contacts = hands.reference_contacts(3)
    g = hand.grasp(contacts)
    two = g.broadcast(2)
    two = two.replace(J=two.J * jnp.array([1.0, 1.01])[:, None, None])
    mask = np.ones((2, 3), bool)
    states = np.array([1, 1, 3], np.int32)
    P = jaxgrasp.QualityParams(mu=0.7)
    fields = ("points", "normals", "J", "S", "center", "contact_stiffness", "Kq", "Kz", "w")

    def design_values(r):
        return r.history, r.per_grasp_final, *r.params.values()

    return {
        "make_grasp": lambda put: jaxgrasp.make_grasp(
            **{k: put(getattr(g, k)) for k in fields}),
        "hand.grasp": lambda put: hand.grasp(contacts, q=put(hand.q0)),
        "stack": lambda put: jaxgrasp.stack([put(g), put(g)]),
        "validate": lambda put: jaxgrasp.validate(put(two)),
        "pcr": lambda put: jaxgrasp.pcr(put(g), put(P)),
        "pcr_batch": lambda put: jaxgrasp.pcr(put(two), contact_mask=put(mask)),
        "pgr_exact": lambda put: jaxgrasp.pgr(put(g), put(P)),
        "pgr_h1": lambda put: jaxgrasp.pgr(put(g), method="h1"),
        "pgr_h2": lambda put: jaxgrasp.pgr(put(g), method="h2", h=2),
        "pgr_batch": lambda put: jaxgrasp.pgr(put(two), method="h2", h=2,
                                              contact_mask=put(mask)),
        "pgr_smooth": lambda put: jaxgrasp.pgr_smooth(put(g), temperature=put(0.1),
                                                      method="h2", h=2),
        "configuration_quality": lambda put: jaxgrasp.configuration_quality(
            put(g), put(states)),
        "internal_force_basis": lambda put: jaxgrasp.internal_force_basis(put(g), put(states)),
        "measures": lambda put: [getattr(measures, name)(put(g)) for name in measures.__all__],
        "optimize_synergies": lambda put: design_values(design.optimize_synergies(
            hand, [put(g)], 3, steps=1, progress=False)),
        "optimize_contacts": lambda put: design_values(design.optimize_contacts(
            hand, contacts, q=put(hand.q0), steps=1, progress=False)),
    }


def check_all() -> dict:
    """``{case: {"0": verdict, "1": verdict}}``, a verdict "same" (every leaf of the result
    equal to the uncommitted call's, NaN where it has NaN), "different", or the error."""
    import jax

    devices = jax.devices()

    def placement(d):
        def put(x):
            if d is None:
                return x
            return jax.tree_util.tree_map(lambda a: jax.device_put(np.asarray(a), devices[d]),
                                          x)
        return put

    def leaves(result):
        return [np.asarray(x) for x in jax.tree_util.tree_leaves(result)]

    verdicts = {}
    for name, call in _cases().items():
        want = leaves(call(placement(None)))
        verdicts[name] = {}
        for d in (0, 1):
            try:
                got = leaves(call(placement(d)))
            except Exception as err:  # noqa: BLE001 - reported, and the test fails
                verdicts[name][str(d)] = f"{type(err).__name__}: {err}"[:500]
                continue
            same = len(got) == len(want) and all(
                a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
                for a, b in zip(want, got))
            verdicts[name][str(d)] = "same" if same else "different"
    return verdicts


def _assert_all_same(verdicts):
    assert set(verdicts) == set(CASES)
    wrong = {k: v for k, v in verdicts.items() if set(v.values()) != {"same"}}
    assert not wrong, wrong


@pytest.mark.slow
def test_committed_inputs_same_values_cache_on():
    """In the test process: the compilation cache on, at least two CPU devices."""
    import jax

    assert len(jax.devices()) >= 2
    _assert_all_same(check_all())


@pytest.mark.slow
def test_committed_inputs_same_values_cache_off():
    """In a process of its own with two CPU devices and the cache off."""
    env = dict(os.environ, JAXGRASP_CACHE_DIR="off")
    env.pop("XLA_FLAGS", None)
    code = ("import sys, json; sys.path.insert(0, sys.argv[1]); import jaxgrasp; "
            "jaxgrasp.setup(cpu_devices=2, compilation_cache=True); "
            "import test_committed as t; print(json.dumps(t.check_all()))")
    proc = subprocess.run([sys.executable, "-c", code, str(HERE)], env=env, text=True,
                          capture_output=True, timeout=1500, cwd=HERE.parent)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _assert_all_same(json.loads(proc.stdout.strip().splitlines()[-1]))
