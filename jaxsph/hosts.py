"""One run over several processes -- hosts, or one process per GPU -- with ``jax.distributed``
(``python -m jaxsph run CONFIG --distributed``; docs/devices.md).

Every process runs the same command on the same files (a shared file system).  ``initialize`` connects them
from the environment; after it ``jax.devices()`` lists every process's devices, and a run with
``run.devices`` = all of them is decomposed over them (``jaxsph.domains``) exactly as over one process's.
Between chunks every process holds the whole state (``to_host`` gathers it: the decisions the host takes --
the cut, the overflows -- are then the same everywhere, with no further messages), and only process 0
writes files (``cli``: the others' ``output.Output`` writes nothing).

The environment: ``JAX_COORDINATOR_ADDRESS`` (host:port of process 0; JAX reads it), ``JAX_NUM_PROCESSES``
and ``JAX_PROCESS_ID`` (read here); where they are not set, JAX's own detection fills them in under SLURM
(``srun``) and Open MPI (``mpirun``).
"""
from __future__ import annotations

import os

import jax
import numpy as np


class HostsError(RuntimeError):
    """The processes could not be connected (the command line: an input error, exit 2)."""


def initialize() -> tuple[int, int]:
    """Connect this process to the others (``jax.distributed.initialize``); returns (process id, count).
    Must come before anything else uses JAX."""
    kwargs = {}
    for key, name in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID")):
        value = os.environ.get(name)
        if value is not None:
            try:
                kwargs[key] = int(value)
            except ValueError:
                raise HostsError(f"{name} = {value!r}: not an integer") from None
    try:
        jax.distributed.initialize(**kwargs)
    except (ValueError, RuntimeError) as e:
        raise HostsError(f"--distributed: could not connect the processes ({e}); set JAX_COORDINATOR_ADDRESS "
                         "(host:port of process 0), JAX_NUM_PROCESSES and JAX_PROCESS_ID, or start the "
                         "processes with srun or mpirun (docs/devices.md)") from None
    return jax.process_index(), jax.process_count()


def is_main() -> bool:
    """Whether this is the process that writes files (process 0; the only one without ``--distributed``)."""
    return jax.process_index() == 0


def to_devices(a, sharding):
    """The host array ``a`` (the same on every process) placed with ``sharding``, each process giving its
    own devices' parts."""
    if jax.process_count() == 1:
        return jax.device_put(a, sharding)
    a = np.asarray(a)
    return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])


def to_host(a):
    """The whole of the array ``a`` on this host (gathered from the other processes where it is split over
    them); other leaves as they are."""
    if not isinstance(a, jax.Array):
        return a
    if a.is_fully_addressable or a.is_fully_replicated:
        return np.asarray(jax.device_get(a))
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(a, tiled=True))
