"""A render's paths spread over the local devices, as one program (``jax.shard_map``).

Path ``p``'s random numbers depend only on the key and ``p``, so with ``D``
devices device ``d`` traces the paths ``[d N / D, (d + 1) N / D)`` and the
sums of the devices add up (``psum``) to the one-device sums, up to the float
rounding of the additions.  On a CPU, ``jax_num_cpu_devices`` (set before JAX
starts; the CLI's ``fit`` does it) makes each core a device: one XLA program
keeps about one core busy, so the fit solves faster on one device per core
(``experiments/results/fit_choices.md``).
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec

AXIS = "paths"


def path_devices(n_paths: int, devices: Optional[Sequence] = None, multiple: int = 1) -> tuple:
    """The devices a render of ``n_paths`` spreads over: the most of ``devices``
    (default: the default backend's devices, those of every process in a
    distributed run) that each get the same whole multiple of ``multiple`` paths."""
    devices = tuple(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("path_devices: no devices given")
    d = len(devices)
    while d > 1 and n_paths % (d * multiple):
        d -= 1
    return devices[:d]


def spread(fn: Callable, devices: tuple, n_paths: int, *args):
    """``fn(start, count, *args)``: sums over the paths ``start .. start + count - 1``
    (a pytree, the same shapes for every range), over all ``n_paths`` paths: on one
    device a plain call, on several one program whose devices take equal ranges
    (``args`` are replicated) and add their sums."""
    if len(devices) == 1:
        return fn(0, n_paths, *args)
    per = n_paths // len(devices)

    def local(*args):
        start = jax.lax.axis_index(AXIS) * per
        return jax.lax.psum(fn(start, per, *args), AXIS)

    mesh = Mesh(np.asarray(devices), (AXIS,))
    return jax.shard_map(local, mesh=mesh, in_specs=(PartitionSpec(),) * len(args),
                         out_specs=PartitionSpec(), check_vma=False)(*args)


def replicated(devices: tuple):
    """The sharding of an argument that every device of ``devices`` reads whole."""
    if len(devices) == 1:
        return jax.sharding.SingleDeviceSharding(devices[0])
    return jax.sharding.NamedSharding(Mesh(np.asarray(devices), (AXIS,)), PartitionSpec())


def local_copy(tree):
    """``tree`` with every array that lives on several processes' devices (the
    replicated result of :func:`spread` in a distributed run) replaced by this
    process's copy, so that it can be read on the host; tracers pass through."""
    def one(x):
        if isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) and not x.is_fully_addressable:
            return x.addressable_data(0)
        return x

    return jax.tree.map(one, tree)


def place(x, sharding):
    """``jax.device_put(x, sharding)``, also where ``sharding`` spans other processes'
    devices: each process places its own copy of a replicated ``x`` on its devices
    (every process holds the same value, so nothing crosses between hosts)."""
    if sharding.is_fully_addressable:
        return jax.device_put(x, sharding)
    copies = [jax.device_put(x, d) for d in sharding.addressable_devices]
    return jax.make_array_from_single_device_arrays(np.shape(x), sharding, copies)
