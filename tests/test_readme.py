"""The README's Python examples run as written and print what their comments promise.

Every ```python block of README.md runs (a) alone in a fresh interpreter and (b) with all the
others, in README order, in one interpreter (so that no block depends on, or breaks, another).
A block that imports ``jaxgrasp.mujoco`` is left out when ``import mujoco`` fails.

Promises: a ``print(...)`` line whose comment starts with a number promises what it prints:
the comment up to its first ":" (``print(x)  # 5.35e-11: one tendon cannot hold it`` promises
``5.35e-11``). Printed text and promise are compared token by token, punctuation ignored:
integers exactly, other numbers as the printed value rounded to the promise's last digit
(and never more than 1e-3 apart, relative), words exactly. The promises of a block are
looked for in its output in order.

Slow blocks run with smaller settings: ``SMALLER`` replaces text in them before they run (and
their promises are then not checked, since they hold for the README's settings only).

Each subprocess enables the compilation cache (the test run's folder, tests/conftest.py) with
a first line that binds no name, so the blocks share compiled programs with each other and
with the rest of the run, and a block that forgets an import still fails.
"""

from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys

import pytest

README = pathlib.Path(__file__).resolve().parent.parent / "README.md"

# text that picks the block -> [(README text, replacement), ...], each found once in it
SMALLER = {
    "design.optimize_synergies(": [
        ("steps=60)", "steps=2)"),  # optimize_synergies: 60 steps take ~40 s on 2 cores
        ('vary=("t", "stiffness"))', 'vary=("t", "stiffness"), steps=2)'),  # default 100
    ],
}

PRELUDE = "__import__('jaxgrasp').enable_compilation_cache()\n"
MARK = "<<< README block {} >>>"

NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
TOKEN = re.compile(rf"{NUMBER}|[A-Za-z_]\w*")
PROMISE = re.compile(r"^\s*print\(.*\)\s*#\s*(" + NUMBER + r"[^:]*)")


def _blocks():
    text = README.read_text(encoding="utf-8")
    return re.findall(r"^```python\n(.*?)^```", text, re.M | re.S)


BLOCKS = _blocks()


def _smaller(code):
    """The block with SMALLER's replacements, and whether any applied."""
    for key, table in SMALLER.items():
        if key in code:
            for old, new in table:
                assert code.count(old) == 1, f"SMALLER: {old!r} not once in the block"
                code = code.replace(old, new)
            return code, True
    return code, False


def _needs_mujoco(code):
    return re.search(r"^\s*(from jaxgrasp import mujoco|import jaxgrasp\.mujoco)", code, re.M)


def _have_mujoco():
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return False
    return True


def _tokens(text):
    return TOKEN.findall(text)


def _same(printed, promised):
    if re.fullmatch(NUMBER, promised):
        if not re.fullmatch(NUMBER, printed):
            return False
        if re.fullmatch(r"[-+]?\d+", promised):
            return re.fullmatch(r"[-+]?\d+", printed) is not None and int(printed) == int(promised)
        mantissa, _, exponent = promised.lower().partition("e")
        decimals = len(mantissa.partition(".")[2])
        unit = 10.0 ** (int(exponent or 0) - decimals)  # of the promise's last digit
        p, q = float(printed), float(promised)
        return abs(p - q) <= min(0.5 * unit * (1 + 1e-9), 1e-3 * abs(q))
    return printed == promised


def _check_promises(code, output, where):
    """How many promises the block makes; each is found in ``output`` in order, or the test
    fails."""
    lines = output.splitlines()
    at, promised = 0, 0
    for m in filter(None, map(PROMISE.match, code.splitlines())):
        promised += 1
        want = _tokens(m.group(1))
        for i in range(at, len(lines)):
            got = _tokens(lines[i])
            if len(got) == len(want) and all(map(_same, got, want)):
                at = i + 1
                break
        else:
            pytest.fail(f"{where}: no output line after line {at} prints {m.group(1).strip()!r}"
                        f"\noutput:\n{output}")
    return promised


def _python(code, timeout):
    assert os.environ.get("JAXGRASP_CACHE_DIR"), "tests/conftest.py sets the run's cache"
    r = subprocess.run([sys.executable, "-c", PRELUDE + code], capture_output=True, text=True,
                       timeout=timeout, cwd=README.parent)
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    return r.stdout


def test_parser():
    assert len(BLOCKS) >= 5
    code = "print(a)  # 48.1207 [2, 1, 2, 1]\nprint(b)  # 5.35e-11: text\nx = 1  # 3"
    assert _check_promises(code, "48.12071354 [2, 1, 2, 1]\n5.3459e-11\n", "ok") == 2
    for bad in ("48.1212 [2, 1, 2, 1]\n5.3459e-11", "48.1207 [2, 1, 2, 3]\n5.3459e-11",
                "48.1207 [2, 1, 2, 1]\n5.36e-11", "5.3459e-11\n48.1207 [2, 1, 2, 1]"):
        with pytest.raises(pytest.fail.Exception):
            _check_promises(code, bad, "bad")
    assert _same("7.46443e-11", "7.46e-11") and _same("CONVERGED", "CONVERGED")
    assert _same("64.66933", "64.67") and not _same("64.676", "64.67")
    assert _same("1.9999999999999998", "2.0") and not _same("2.4", "2.0")
    assert not _same("2.0", "2") and not _same("MAX_STEPS", "CONVERGED")


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("i", range(len(BLOCKS)))
def test_block_alone(i):
    code, smaller = _smaller(BLOCKS[i])
    if _needs_mujoco(code) and not _have_mujoco():
        pytest.skip("needs the mujoco extra")
    output = _python(code, timeout=540)
    if not smaller:
        _check_promises(code, output, f"README block {i}")


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_blocks_in_order():
    parts, checked = [], {}
    for i, block in enumerate(BLOCKS):
        code, smaller = _smaller(block)
        if _needs_mujoco(code) and not _have_mujoco():
            continue
        parts.append(f"print({MARK.format(i)!r}, flush=True)\n{code}")
        if not smaller:
            checked[i] = code
    output = _python("\n".join(parts), timeout=840)
    pieces = re.split(r"^<<< README block (\d+) >>>$", output, flags=re.M)
    outputs = {int(k): text for k, text in zip(pieces[1::2], pieces[2::2])}
    promised = sum(_check_promises(code, outputs[i], f"README block {i}, run after the others")
                   for i, code in checked.items())
    # the quick start's and the batch example's promises at least (4; 5 with MuJoCo)
    assert promised >= 4, f"only {promised} promises checked in blocks {sorted(checked)}"
