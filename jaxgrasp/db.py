"""Grasp databases: an HDF5 (or NPZ) layout of many grasps with different contact counts.

Layout (HDF5 via h5py; the same names as arrays in an NPZ file). N grasps padded to a
common contact count ``nc`` (``mask`` marks the real contacts), nq joints, nz synergies:

==========================  ======================  ==========================================
dataset                      shape                   meaning
==========================  ======================  ==========================================
``points``                   (N, nc, 3)              contact points (world frame)
``normals``                  (N, nc, 3)              inward unit normals
``mask``                     (N, nc) bool            True for a real contact, False for padding
``J``                        (N, 3 nc, nq)           hand Jacobian (rows of padded contacts: any)
``S``                        (N, nq, nz) or (nq, nz) synergy matrix, per grasp or shared
``center``                   (N, 3)                  object centre (optional: mean of the real
                                                     contacts)
``contact_stiffness``        (N, nc, 3)              optional, default 1
``Kq``                       (N, nq, nq) or (nq, nq) optional, default identity
``Kz``                       (N, nz, nz) or (nz, nz) optional, default identity
``w``                        (N, 6)                  optional external wrench, default 0
``mu``, ``fmin``, ``fmax``   (N,)                    optional per-grasp parameters (else the
                                                     scoring defaults)
``object_id``                (N,) string             optional metadata
==========================  ======================  ==========================================

Instead of ``points`` and ``J``, a database of a known hand (file attribute ``hand``:
``"paradigmatic"`` or ``"fig1_arm"``) may store ``q`` (N, nq) joint angles and ``contacts``
(N, nc, 3) rows ``(finger, link, t)``; points and J are then computed by the hand's
kinematics when grasps are read (batched, jit), ``S`` defaults to the hand's first
``synergies`` (attribute, default 3) columns and ``normals`` (optional then) to SynGrasp's
default object (towards the centroid of the real contacts).

File attributes: ``format = "jaxgrasp-db"``, ``version = 1``, and free-form ``source``,
``hand``, ``units``. Padded contacts never reach a result (``contact_mask`` of
:func:`jaxgrasp.pcr` / :func:`jaxgrasp.pgr`): scoring a padded grasp gives the values of the
unpadded one, and grasps of different nc score in one compiled call.

Example:
  >>> from jaxgrasp import db
  >>> path = db.example_db("example.h5", n=100)                  # doctest: +SKIP
  >>> data = db.read(path)                                       # doctest: +SKIP
  >>> data.n, data.nc, data.grasps(slice(0, 10)).points.shape    # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax.numpy as jnp
import numpy as np

from jaxgrasp import objects
from jaxgrasp._grasp import Grasp, make_grasp
from jaxgrasp._prepare import fill_padding, stack
from jaxgrasp._io import atomic_path

FORMAT, VERSION = "jaxgrasp-db", 1
_REQUIRED = ("points", "normals", "mask", "J", "S")
_OPTIONAL = ("center", "contact_stiffness", "Kq", "Kz", "w", "mu", "fmin", "fmax", "q",
             "contacts")
#: hands a database may name instead of storing points and J
KNOWN_HANDS = ("paradigmatic", "fig1_arm")


def _known_hand(name):
    from jaxgrasp import hands

    if name not in KNOWN_HANDS:
        raise LayoutError(f"attribute 'hand': expected one of {KNOWN_HANDS} for a database of "
                          f"joint angles and contacts, got {name!r}")
    return hands.paradigmatic() if name == "paradigmatic" else hands.fig1_arm()


def _kinematics(arrays: dict, attrs: dict, where: str) -> None:
    """Fill points, J (and S, normals) of a known-hand database from q and contacts."""
    import jax

    hand = _known_hand(attrs.get("hand"))
    q, c = arrays["q"], arrays["contacts"]
    if q.ndim != 2 or q.shape[1] != hand.nq:
        raise LayoutError(f"{where}: dataset 'q' expected shape (N, {hand.nq}), got {q.shape}")
    if c.ndim != 3 or c.shape[0] != q.shape[0] or c.shape[2] != 3:
        raise LayoutError(f"{where}: dataset 'contacts' expected shape ({q.shape[0]}, nc, 3) "
                          f"rows (finger, link, t), got {c.shape}")
    fn = jax.jit(jax.vmap(lambda qq, cc: (
        hand.indexed_contact_points(qq, cc[:, 0].astype(int), cc[:, 1].astype(int), cc[:, 2]),
        hand.indexed_contact_jacobian(qq, cc[:, 0].astype(int), cc[:, 1].astype(int),
                                      cc[:, 2]))))
    pts, J = (np.asarray(x) for x in fn(jnp.asarray(q), jnp.asarray(c, jnp.float64)))
    arrays["points"], arrays["J"] = pts, J
    arrays.setdefault("mask", np.ones(c.shape[:2], bool))
    if "S" not in arrays:
        arrays["S"] = np.asarray(hand.synergy_matrix(int(attrs.get("synergies", 3))))
    if "normals" not in arrays:
        _, normals = objects.centroid_normals(pts, arrays.get("center"), arrays["mask"])
        arrays["normals"] = np.asarray(normals)
_PARAMS = ("mu", "fmin", "fmax")


class LayoutError(ValueError):
    """A database does not follow the layout (names the dataset and what was expected)."""


@dataclasses.dataclass
class GraspDB:
    """A grasp database in memory (numpy arrays; see the module doc for the fields)."""

    arrays: dict
    attrs: dict

    @property
    def n(self) -> int:
        return int(self.arrays["points"].shape[0])

    @property
    def nc(self) -> int:
        return int(self.arrays["points"].shape[1])

    @property
    def nq(self) -> int:
        return int(self.arrays["J"].shape[-1])

    @property
    def nz(self) -> int:
        return int(self.arrays["S"].shape[-1])

    @property
    def mask(self) -> np.ndarray:
        return self.arrays["mask"]

    @property
    def object_id(self) -> np.ndarray | None:
        return self.arrays.get("object_id")

    def grasps(self, rows=slice(None)) -> Grasp:
        """The batched Grasp of ``rows`` (a slice or index array)."""
        a = self.arrays
        pick = lambda name: a[name][rows]  # noqa: E731
        shared = lambda name, nd: (a[name] if a[name].ndim == nd else a[name][rows])  # noqa: E731
        points, mask = pick("points"), pick("mask")
        m = len(points)
        center = pick("center") if "center" in a else objects.centroid(points, mask)
        nq, nz = self.nq, self.nz
        S = np.broadcast_to(shared("S", 2), (m, nq, nz))
        kw = {}
        if "Kq" in a:
            kw["Kq"] = np.broadcast_to(shared("Kq", 2), (m, nq, nq))
        if "Kz" in a:
            kw["Kz"] = np.broadcast_to(shared("Kz", 2), (m, nz, nz))
        if "contact_stiffness" in a:
            kw["contact_stiffness"] = pick("contact_stiffness")
        if "w" in a:
            kw["w"] = pick("w")
        # padding may hold anything: give it the engine's stand-in values before the checks
        # of make_grasp
        points, normals, J, stiff = fill_padding(mask, points, pick("normals"), pick("J"),
                                                 center, kw.get("contact_stiffness"))
        if stiff is not None:
            kw["contact_stiffness"] = stiff
        return make_grasp(points, normals, J, S, center=center, **kw)

    def params(self, rows=slice(None)) -> dict:
        """Per-grasp ``mu`` / ``fmin`` / ``fmax`` of ``rows`` that the database stores."""
        return {k: self.arrays[k][rows] for k in _PARAMS if k in self.arrays}


def _check(arrays: dict, where: str, attrs: dict | None = None) -> None:
    if "q" in arrays or "contacts" in arrays:
        if not ("q" in arrays and "contacts" in arrays):
            raise LayoutError(f"{where}: datasets 'q' and 'contacts' go together")
        if "points" not in arrays or "J" not in arrays:
            _kinematics(arrays, attrs or {}, where)
    for name in _REQUIRED:
        if name not in arrays:
            raise LayoutError(f"{where}: missing dataset {name!r} (required: "
                              f"{', '.join(_REQUIRED)})")
    p = arrays["points"]
    if p.ndim != 3 or p.shape[2] != 3:
        raise LayoutError(f"{where}: dataset 'points' expected shape (N, nc, 3), got {p.shape}")
    n, nc = p.shape[:2]
    J = arrays["J"]
    if J.ndim != 3 or J.shape[:2] != (n, 3 * nc):
        raise LayoutError(f"{where}: dataset 'J' expected shape ({n}, {3 * nc}, nq), got "
                          f"{J.shape}")
    nq = J.shape[2]
    S = arrays["S"]
    if not ((S.ndim == 2 and S.shape[0] == nq) or (S.ndim == 3 and S.shape[:2] == (n, nq))):
        raise LayoutError(f"{where}: dataset 'S' expected shape ({n}, {nq}, nz) or ({nq}, nz), "
                          f"got {S.shape}")
    nz = S.shape[-1]
    want = {"normals": (n, nc, 3), "mask": (n, nc), "center": (n, 3),
            "contact_stiffness": (n, nc, 3), "w": (n, 6), "mu": (n,), "fmin": (n,),
            "fmax": (n,), "object_id": (n,)}
    either = {"Kq": [(nq, nq), (n, nq, nq)], "Kz": [(nz, nz), (n, nz, nz)]}
    for name, shape in want.items():
        if name in arrays and arrays[name].shape != shape:
            raise LayoutError(f"{where}: dataset {name!r} expected shape {shape}, got "
                              f"{arrays[name].shape}")
    for name, shapes in either.items():
        if name in arrays and arrays[name].shape not in shapes:
            raise LayoutError(f"{where}: dataset {name!r} expected shape {shapes[0]} or "
                              f"{shapes[1]}, got {arrays[name].shape}")
    if arrays["mask"].dtype != np.bool_:
        raise LayoutError(f"{where}: dataset 'mask' expected booleans, got {arrays['mask'].dtype}")


def read(path) -> GraspDB:
    """Read a database (``.h5``/``.hdf5`` with h5py, or ``.npz``), checking the layout."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"database: no such file: {path}")
    arrays, attrs = {}, {}
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (ValueError, OSError) as e:
            if "allow_pickle" in str(e):  # pickled objects: loading them could run code
                raise LayoutError(f"{path}: holds a dataset of Python objects, which is not "
                                  "loaded (it could run code); write it again with "
                                  "jaxgrasp.db.write, which stores strings as text") from None
            raise LayoutError(f"{path}: not a readable NPZ file ({e})") from None
    else:
        import h5py

        try:
            f = h5py.File(path, "r")
        except OSError as e:
            raise LayoutError(f"{path}: not a readable HDF5 file ({e})") from None
        with f:
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
            for name in _REQUIRED + _OPTIONAL + ("object_id",):
                if name in f:
                    arrays[name] = f[name][()]
    if "object_id" in arrays and arrays["object_id"].dtype.kind in "OS":
        arrays["object_id"] = np.array([x.decode() if isinstance(x, bytes) else str(x)
                                        for x in arrays["object_id"]])
    _check(arrays, str(path), attrs)
    return GraspDB(arrays=arrays, attrs=attrs)


_DB_SUFFIXES = (".h5", ".hdf5", ".npz")


def _check_suffix(path: pathlib.Path) -> None:
    """A database path: its suffix, and a folder that exists (a missing one is named, not
    the temporary file that could not be made in it)."""
    if path.suffix not in _DB_SUFFIXES:
        raise ValueError(f"out: expected a database path ending in .h5, .hdf5 or .npz, got "
                         f"{path}")
    if not path.parent.is_dir():
        raise ValueError(f"out: no folder {path.parent} for {path.name} (expected an existing "
                         "folder)")


def _storable(name: str, v: np.ndarray) -> np.ndarray:
    """``v`` as :func:`read` reads it back: strings (an object or bytes array of them) as a
    fixed-width unicode array, which an NPZ file stores without pickling."""
    if v.dtype.kind not in "OS":
        return v
    other = [x for x in v.ravel() if not isinstance(x, (str, bytes))]
    if other:
        raise LayoutError(f"dataset {name!r}: expected numbers or strings, got an object of "
                          f"type {type(other[0]).__name__}")
    return np.array([x.decode() if isinstance(x, bytes) else x for x in v.ravel()],
                    dtype=str).reshape(v.shape)


def write(path, arrays: dict, **attrs) -> pathlib.Path:
    """Write a database atomically (a temporary file in the same folder, then a rename).

    ``arrays``: the datasets of the layout (numpy-convertible); ``attrs``: file attributes.
    """
    path = pathlib.Path(path)
    _check_suffix(path)
    arrays = {k: _storable(k, np.asarray(v)) for k, v in arrays.items()}
    if "mask" not in arrays and "points" in arrays:
        arrays["mask"] = np.ones(arrays["points"].shape[:2], bool)
    _check(dict(arrays), str(path), attrs)  # on a copy: kinematics are not stored
    with atomic_path(path) as tmp:
        if path.suffix == ".npz":
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
        else:
            import h5py

            with h5py.File(tmp, "w") as f:
                f.attrs.update({"format": FORMAT, "version": VERSION, **attrs})
                for k, v in arrays.items():
                    if v.dtype.kind == "U":
                        f.create_dataset(k, data=v.astype(object), dtype=h5py.string_dtype())
                    else:
                        f.create_dataset(k, data=v)
    return path


def from_grasps(grasps, object_ids=None, nc: int | None = None) -> dict:
    """Arrays of the layout from a list of (unbatched) Grasps of any contact counts, padded to
    ``nc`` (default the largest). All grasps need the same nq and nz."""
    g, mask = stack(grasps, nc)
    out = {name: np.asarray(getattr(g, name)) for name in (
        "points", "normals", "J", "S", "center", "contact_stiffness", "Kq", "Kz", "w")}
    out["mask"] = np.asarray(mask)
    if object_ids is not None:
        out["object_id"] = np.asarray([str(x) for x in object_ids])
    return out


def example_db(path, n: int = 1000, *, nc_range=(3, 6), synergies: int = 3, seed: int = 0):
    """Write an example database: the paradigmatic hand at its mean posture with random
    contact sets of ``nc_range`` contacts (distinct (finger, link) pairs, t uniform in
    [0.2, 0.8]), SynGrasp's default object (normals towards the centroid)."""
    from jaxgrasp import hands

    _check_suffix(pathlib.Path(path))  # before the kinematics
    if n < 1 or not 1 <= nc_range[0] <= nc_range[1] <= 20:
        raise ValueError(f"n, nc_range: expected n >= 1 and 1 <= lo <= hi <= 20, got {n}, "
                         f"{nc_range}")
    hand = hands.paradigmatic()
    rng = np.random.default_rng(seed)
    links = [(f, l) for f in range(1, 6) for l in range(2, 5)]
    q = jnp.asarray(hand.q0)
    S = np.asarray(hand.synergy_matrix(synergies))
    nc_max = nc_range[1]
    out = dict(points=np.zeros((n, nc_max, 3)), mask=np.zeros((n, nc_max), bool),
               J=np.zeros((n, 3 * nc_max, hand.nq)))
    # a contact point is affine in t along its link, and so is its Jacobian: interpolate
    # between the two ends of every link (two kinematics calls in all)
    ends = [np.asarray(hand.contact_points(q, [(f, l, t) for f, l in links])) for t in (0.0, 1.0)]
    jac = [np.asarray(hand.contact_jacobian(q, [(f, l, t) for f, l in links])).reshape(
        len(links), 3, hand.nq) for t in (0.0, 1.0)]
    ids = []
    for i in range(n):
        k = int(rng.integers(nc_range[0], nc_range[1] + 1))
        pick = np.sort(rng.choice(len(links), size=k, replace=False))
        t = rng.uniform(0.2, 0.8, size=k)[:, None]
        pts = ends[0][pick] + t * (ends[1][pick] - ends[0][pick])
        J = jac[0][pick] + t[:, :, None] * (jac[1][pick] - jac[0][pick])
        out["points"][i, :k] = pts
        out["mask"][i, :k] = True
        out["J"][i, :3 * k] = J.reshape(3 * k, hand.nq)
        ids.append(f"random-{k}c")
    center, normals = objects.centroid_normals(out["points"], mask=out["mask"])
    out["center"], out["normals"] = np.asarray(center), np.asarray(normals)
    out["S"] = S
    out["object_id"] = np.array(ids)
    return write(path, out, source=f"jaxgrasp example_db(n={n}, seed={seed})",
                 hand="paradigmatic", units="mm")
