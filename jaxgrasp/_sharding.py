"""Where a program runs: one way to run a function on each of several local devices
(``shard_map``), and the placement of its inputs (:func:`placed`)."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, SingleDeviceSharding
from jax.sharding import PartitionSpec as P

try:
    from jax import shard_map
except ImportError:  # older JAX
    from jax.experimental.shard_map import shard_map


def placed(args, n_dev: int):
    """``args`` ready for a program on the first ``n_dev`` local devices.

    Uncommitted arrays (those a direct call makes) go where the program runs. An array
    committed to a device (the output of an earlier computation, a ``jax.device_put``) fixes
    where a jitted call runs, and one that does not match the program's devices stops the
    call ("incompatible devices"). So, only where some argument is committed: for a program
    on several devices the committed arrays are put on all of them (replicated, as the
    program takes its inputs); for one device they stay where they are if they share one
    device, else they all go to the first local device. Traced values pass through.
    """
    committed = [x for x in jax.tree_util.tree_leaves(args) if _committed(x)]
    if not committed:
        return args
    if n_dev == 1:
        if len(set().union(*(x.sharding.device_set for x in committed))) == 1:
            return args
        target = SingleDeviceSharding(jax.local_devices()[0])
    else:
        target = NamedSharding(Mesh(np.array(jax.local_devices()[:n_dev]), ("d",)), P())
    return jax.tree_util.tree_map(
        lambda x: jax.device_put(x, target) if _committed(x) else x, args)


def _committed(x) -> bool:
    """Whether ``x`` is a concrete array committed to its devices."""
    return isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) and x.committed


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
