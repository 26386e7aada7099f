"""Shared fixtures: jaxgrasp.setup() (float64, the XLA flags, the compilation cache), reference
data, grasps.

The reference data (``syngrasp_values``, ``grasp15_ref``) are read from tests/data/reference.json,
the numbers the tests use from SynGrasp 2.2 for the paradigmatic hand of Pozzi, Malvezzi,
Prattichizzo (IEEE RA-L 2017); its "source" field has the citation and
tests/data/make_reference.py regenerates it."""

from __future__ import annotations

import json
import os
import pathlib
import tempfile

import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import paper

# one compilation cache for the test run, never the user's: this process, the other workers
# of a parallel run (pytest-xdist names the run) and the `jaxgrasp` subprocesses share it, so
# a program compiled once is read back everywhere else (after jax.clear_caches() too)
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID")
os.environ.setdefault("JAXGRASP_CACHE_DIR", os.path.join(
    tempfile.gettempdir(), f"jaxgrasp-test-cache-{_RUN}") if _RUN else
    tempfile.mkdtemp(prefix="jaxgrasp-test-cache-"))
# float64 and the XLA flags, before any array; at least two CPU devices, so that the
# sharded paths run (and are compared with one device) in this process on any machine
jaxgrasp.setup(cpu_devices=max(2, os.cpu_count() or 1), compilation_cache=True)

REFERENCE = pathlib.Path(__file__).resolve().parent / "data" / "reference.json"


@pytest.fixture(scope="session")
def _reference():
    return json.loads(REFERENCE.read_text())


@pytest.fixture(scope="session")
def syngrasp_values(_reference):
    """SynGrasp 2.2's contact lists (``contacts[nc]``), its BF/H1/H2 results for nc = 3...6
    (``values[nc][method]``) and the paper-convention values (``paper_convention``)."""
    return _reference["syngrasp"]


@pytest.fixture(scope="session")
def grasp15_ref(_reference):
    """SynGrasp's 15-contact power grasp: posture, contacts, normals, G, J, S, Kq, Kz."""
    return _reference["grasp15"]


@pytest.fixture(scope="session")
def hand():
    return jaxgrasp.hands.paradigmatic()


@pytest.fixture(scope="session")
def ref_grasps(hand):
    return {nc: hand.grasp(jaxgrasp.hands.reference_contacts(nc)) for nc in (3, 4, 5, 6)}


def as_numpy(grasp):
    return dict(
        points=np.asarray(grasp.points), normals=np.asarray(grasp.normals),
        center=np.asarray(grasp.center), J=np.asarray(grasp.J), S=np.asarray(grasp.S),
        stiffness=np.asarray(grasp.contact_stiffness), Kq=np.asarray(grasp.Kq),
        Kz=np.asarray(grasp.Kz), w=np.asarray(grasp.w),
    )


def pytest_configure(config):
    # warnings are errors (also set in pyproject.toml, repeated so the suite never runs lax)
    config.addinivalue_line("filterwarnings", "error")


# The test files with the most test time (docs/performance.md, "The test suite"), longest
# first: the two workers take one file at a time (--dist loadfile), and a long file that
# starts last keeps one worker busy after the other has run out of files. The other files
# follow in their usual order. pyproject.toml's --no-loadscope-reorder keeps this order:
# without it, xdist hands out the files with the most tests first, and the subprocess-heavy
# files of few tests (test_scale.py, test_sim_success.py) start last.
SLOWEST_FIRST = ("test_scale.py", "test_search.py", "test_db_cli.py", "test_grad.py",
                 "test_paper.py", "test_readme.py", "test_sim_success.py", "test_engine.py",
                 "test_padding.py", "test_queue.py", "test_reference_values.py",
                 "test_hand_models.py", "test_design.py", "test_properties.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept


RELEASE_AT_MAPS = 25_000
RELEASE_AT_RSS_GB = 4


def _must_release() -> bool:
    """Whether this process is near a limit: Linux's 65,530 memory maps per process (each
    compiled program maps a few hundred, jaxgrasp._setup), or a share of the memory that
    leaves room for the other worker and the subprocesses. Without /proc: always."""
    try:
        with open("/proc/self/maps") as f:
            maps = sum(1 for _ in f)
        with open("/proc/self/status") as f:
            rss_kb = next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS:"))
    except (OSError, StopIteration, ValueError):
        return True
    return maps >= RELEASE_AT_MAPS or rss_kb >= RELEASE_AT_RSS_GB * 2**20


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after a test module when the process nears a limit: one
    process that held every program of the gradient and design tests crashed in a later
    XLA compilation (segfault in backend_compile, 2-core CI). Below the limits the next
    modules reuse the programs in memory instead of tracing and loading them again."""
    yield
    if _must_release():
        # JAX's programs and the stored programs this process loaded (jaxgrasp._cache)
        paper.release_programs()


@pytest.fixture
def run_small_notebook(monkeypatch):
    """Run notebooks/<name> with JAXGRASP_NOTEBOOK_SMALL=1; return its namespace."""
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "notebooks"))
    try:
        import run_notebook
    finally:
        sys.path.pop(0)
    monkeypatch.setenv("JAXGRASP_NOTEBOOK_SMALL", "1")
    return lambda name: run_notebook.run(root / "notebooks" / name)
