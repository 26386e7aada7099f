"""The measures as a pipeline: each host stage (check, prepare, configurations, program,
result) is entered once, in that order, and none calls back into an earlier one
(docs/architecture.md)."""

import sys

import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import hands, quality

#: the stage of each module a measure calls into directly
STAGES = {"jaxgrasp._checks": "check", "jaxgrasp._prepare": "prepare",
          "jaxgrasp._pgr": "pgr", "jaxgrasp._configuration": "program",
          "jaxgrasp._smooth": "program", "jaxgrasp._result": "result"}


def _python_face(fn):
    """A Python function of ``fn``'s module and name that calls ``fn`` (a compiled program
    is called without a Python frame of its own module)."""
    ns = {"__name__": fn.__module__, "_fn": fn}
    exec(f"def {fn.__name__}(*a, **k):\n    return _fn(*a, **k)", ns)
    return ns[fn.__name__]


def _stage_calls(monkeypatch, fn, *args, **kwargs):
    """The modules that ``fn`` (a function of ``quality``) calls directly, in call order,
    and the functions called, as (module, name) pairs."""
    for name in ("flatten", "unflatten"):
        monkeypatch.setattr(quality, name, _python_face(getattr(quality, name)))
    code = fn.__code__
    seen = []

    def profile(frame, event, arg):
        if event == "call" and frame.f_back is not None and frame.f_back.f_code is code:
            seen.append((frame.f_globals.get("__name__"), frame.f_code.co_name))

    sys.setprofile(profile)
    try:
        out = fn(*args, **kwargs)
    finally:
        sys.setprofile(None)
    return out, seen


def _stages(seen):
    """The stages of the calls, consecutive repeats collapsed (a stage of several calls)."""
    out = []
    for module, _ in seen:
        stage = STAGES.get(module)
        if stage is not None and (not out or out[-1] != stage):
            out.append(stage)
    return out


@pytest.fixture(scope="module")
def grasp3():
    return hands.paradigmatic().grasp(hands.reference_contacts(3))


@pytest.mark.parametrize("method", ["exact", "h1", "h2"])
def test_pgr_enters_each_stage_once(monkeypatch, grasp3, method):
    res, seen = _stage_calls(monkeypatch, quality.pgr, grasp3, method=method, h=3)
    assert int(res.status) == 0
    assert _stages(seen) == ["check", "prepare", "pgr", "result"], seen
    names = [name for module, name in seen if module == "jaxgrasp._pgr"]
    assert names == ["configuration_set", "best_configuration"], seen


def test_pcr_and_one_configuration_enter_each_stage_once(monkeypatch, grasp3):
    mask = np.array([True, True, True])
    for fn, args, kwargs in ((quality.pcr, (grasp3,), {"contact_mask": mask}),
                             (quality.configuration_quality, (grasp3, [1, 1, 1]), {}),
                             (quality.pgr_smooth, (grasp3,), {"temperature": 0.1})):
        _, seen = _stage_calls(monkeypatch, fn, *args, **kwargs)
        assert _stages(seen) == ["check", "prepare", "program", "result"], (fn.__name__, seen)


def test_the_stages_agree_with_the_measures(grasp3):
    # the pipeline's pieces called by hand give the measure's result, bit for bit
    from jaxgrasp._pgr import best_configuration, configuration_set
    from jaxgrasp._prepare import flatten
    from jaxgrasp._result import unflatten

    params = jaxgrasp.QualityParams()
    flat = flatten(grasp3, params)
    assert flat.mask.shape == (1, 3) and flat.batch == ()
    np.testing.assert_array_equal(np.asarray(flat.attached), [[1, 1, 1]])
    configs = configuration_set(flat, "h1", 3, 1.0, "paper", 1)
    by_hand = unflatten(best_configuration(flat, configs, "paper", 1024, True, 1), flat.batch)
    direct = jaxgrasp.pgr(grasp3, method="h1")
    for field in ("value", "states", "lam", "status", "n_solved"):
        np.testing.assert_array_equal(np.asarray(getattr(by_hand, field)),
                                      np.asarray(getattr(direct, field)))
