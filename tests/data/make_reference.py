"""Regenerate tests/data/reference.json from SynGrasp 2.2's reference data.

    python tests/data/make_reference.py [REFERENCE_DIR]

REFERENCE_DIR holds ``syngrasp_values.json`` and ``paradigmatic_grasp15.json`` (default:
``../shared/reference`` relative to the repository root). Only the numbers the tests read are
written: the contact lists, the BF/H1/H2 values for nc = 3...6, the paper-convention values
and the fields of the 15-contact grasp; the output is the only file the tests load.
"""

from __future__ import annotations

import argparse
import json
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = pathlib.Path(__file__).resolve().parent / "reference.json"

SOURCE = (
    "Numbers extracted from the public SynGrasp 2.2 MATLAB toolbox (M. Malvezzi, G. Gioioso, "
    "G. Salvietti, D. Prattichizzo) and its saved result workspaces, for the paradigmatic hand "
    "of M. Pozzi, M. Malvezzi, D. Prattichizzo, \"On Grasp Quality Measures: Grasp Robustness "
    "and Contact Force Distribution in Underactuated and Compliant Robotic Hands\", IEEE "
    "Robotics and Automation Letters 2(1), 2017."
)

FIELDS = {
    "syngrasp.contacts[nc]": "(finger, link, t) of each contact of the reference grasp with "
                             "nc contacts (nc = 3 ... 15)",
    "syngrasp.values[nc][method]": "SynGrasp 2.2's own results for nc = 3 ... 6, methods BF "
                                   "(all 3^nc contact states), H1, H2 (3 attached contacts): "
                                   "pgr and best_states (1 attached, 2 sliding, 3 detached); "
                                   "syngrasp convention (a sliding contact's world-z force)",
    "syngrasp.paper_convention.values[nc].BF": "exact PGR and best states for nc = 3, 4 with a "
                                               "sliding contact's force along its normal (not "
                                               "SynGrasp output: an independent converged "
                                               "reference of the same model)",
    "grasp15": "the 15-contact power grasp at q = [0, qm], 3 synergies, world frame (mm): "
               "q_21 posture, contact_finger_link_t, contact_points, object_center, inward "
               "unit normals, G_6x45 (rows force then moment about the centre), J_45x21, "
               "S_21x3, Kq, Kz",
}

SYNGRASP_METHODS = ("BF", "H1", "H2")
SYNGRASP_NC = ("3", "4", "5", "6")
PAPER_NC = ("3", "4")
GRASP15_KEYS = ("q_21", "contact_finger_link_t", "contact_points", "object_center", "normals",
                "G_6x45", "J_45x21", "S_21x3", "Kq", "Kz")


def _result(r):
    return {"pgr": r["pgr"], "best_states": r["best_states"]}


def extract(ref_dir: pathlib.Path) -> dict:
    sv = json.loads((ref_dir / "syngrasp_values.json").read_text())
    g15 = json.loads((ref_dir / "paradigmatic_grasp15.json").read_text())
    syngrasp = {
        "contacts": sv["contacts"],
        "values": {nc: {m: _result(sv["values"][nc][m]) for m in SYNGRASP_METHODS}
                   for nc in SYNGRASP_NC},
        "paper_convention": {"values": {nc: {"BF": _result(sv["paper_convention"]["values"][nc]["BF"])}
                                        for nc in PAPER_NC}},
    }
    grasp15 = {k: g15[k] for k in GRASP15_KEYS}
    return {"source": SOURCE, "fields": FIELDS, "syngrasp": syngrasp, "grasp15": grasp15}


def _dump(obj, indent=0):
    """JSON with one line per innermost list (a matrix row), floats written exactly."""
    pad = " " * indent
    if isinstance(obj, dict):
        items = [f'{pad}  {json.dumps(k)}: {_dump(v, indent + 2).lstrip()}' for k, v in obj.items()]
        return pad + "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, list) and obj and isinstance(obj[0], list):
        rows = [_dump(v, indent + 2) for v in obj]
        return pad + "[\n" + ",\n".join(rows) + "\n" + pad + "]"
    return pad + json.dumps(obj)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reference_dir", nargs="?", type=pathlib.Path,
                    default=ROOT.parent / "shared" / "reference",
                    help="folder with syngrasp_values.json and paradigmatic_grasp15.json")
    ap.add_argument("-o", "--output", type=pathlib.Path, default=OUT)
    args = ap.parse_args(argv)
    data = extract(args.reference_dir)
    args.output.write_text(_dump(data) + "\n")
    # the file must read back to exactly what was extracted
    assert json.loads(args.output.read_text()) == data
    print(f"wrote {args.output} ({args.output.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
