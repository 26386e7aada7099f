"""One way to run a function on each of several local devices (``shard_map``)."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

try:
    from jax import shard_map
except ImportError:  # older JAX
    from jax.experimental.shard_map import shard_map


def per_device(fn, n_dev: int, split):
    """``fn`` run on each of the first ``n_dev`` local devices.

    ``split`` has one bool per argument: True gives each device its own slice of the
    argument's leading axis (length ``n_dev``; the device sees it without that axis),
    False gives every device the whole argument. The outputs are stacked along a new leading
    axis of length ``n_dev``. Everything the devices use must be an argument: arrays closed
    over by the body break under an enclosing jit of a derivative.
    """
    mesh = Mesh(np.array(jax.local_devices()[:n_dev]), ("d",))

    def body(*args):
        args = [jax.tree_util.tree_map(lambda x: x[0], a) if s else a
                for a, s in zip(args, split)]
        return jax.tree_util.tree_map(lambda x: x[None], fn(*args))

    return shard_map(body, mesh=mesh, in_specs=tuple(P("d") if s else P() for s in split),
                     out_specs=P("d"), check_vma=False)
