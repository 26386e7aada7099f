"""Execute a notebook's code cells in one namespace and (optionally) store their outputs.

Used by the test suite (``tests/test_notebooks.py``, small settings) and to refresh the
committed outputs: ``python notebooks/run_notebook.py notebooks/synergy_design.ipynb``.
Printed text and every matplotlib figure a cell leaves open become the cell's outputs; the
notebook file is replaced atomically (written next to it, then renamed).
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import pathlib
import sys
import tempfile


def run(path, write: bool = False, env: dict | None = None) -> dict:
    """Run the code cells of ``path``; return the namespace. ``env``: variables to set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = pathlib.Path(path)
    nb = json.loads(path.read_text())
    os.environ.update(env or {})
    ns: dict = {"__name__": "__main__"}
    count = 0
    for cell in nb["cells"]:
        if cell["cell_type"] != "code":
            continue
        count += 1
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            exec(compile("".join(cell["source"]), f"{path.name}[cell {count}]", "exec"), ns)
        outputs = []
        if buf.getvalue():
            outputs.append({"output_type": "stream", "name": "stdout",
                            "text": buf.getvalue().splitlines(keepends=True)})
        for num in plt.get_fignums():
            png = io.BytesIO()
            plt.figure(num).savefig(png, format="png", dpi=80, bbox_inches="tight")
            outputs.append({"output_type": "display_data", "metadata": {},
                            "data": {"image/png": base64.b64encode(png.getvalue()).decode(),
                                     "text/plain": ["<Figure>"]}})
        plt.close("all")
        cell["outputs"], cell["execution_count"] = outputs, count
    if write:
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".ipynb")
        with os.fdopen(fd, "w") as f:
            json.dump(nb, f, indent=1)
            f.write("\n")
        os.replace(tmp, path)
    return ns


if __name__ == "__main__":
    run(sys.argv[1], write=True)
