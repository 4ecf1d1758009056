"""Several processes, on one host or many, as one JAX runtime (``jax.distributed``).

Once :func:`initialize` has run in every process, ``jax.devices()`` lists
every process's devices, and a render spreads its paths over all of them in
one program (:mod:`jaxvpt.runtime.devices`): each process traces its share and a
collective adds the sums (CPU: gloo; GPU: NCCL), so every process holds the
whole image.  Process 0 writes the outputs (:func:`is_main`).

The coordinator is a network service that process 0 starts.  It binds only to
the address it is given (``127.0.0.1:PORT`` on one host; on a cluster the
first node's address on the private network), not to every interface, and
has no authentication: keep it on loopback or a private network.
"""

from __future__ import annotations

import os
from typing import Optional

import jax

# tasks of the job step, set by the launchers jax.distributed detects by itself (srun, mpirun; a batch
# script run without srun has no step of several tasks)
CLUSTER_VARIABLES = {"SLURM_STEP_NUM_TASKS": "Slurm", "OMPI_COMM_WORLD_SIZE": "Open MPI"}


class DistributedError(RuntimeError):
    """A distributed run could not start, or lost one of its processes."""


def launch_settings(coordinator: Optional[str] = None, num_processes: Optional[int] = None,
                    process_id: Optional[int] = None, environ=os.environ) -> Optional[dict]:
    """The run's processes from the arguments, else from the environment
    (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``, or a
    Slurm / Open MPI job of more than one task, which JAX detects itself); None
    for a run of one process."""
    coordinator = coordinator or environ.get("JAX_COORDINATOR_ADDRESS") or None
    if num_processes is None and environ.get("JAX_NUM_PROCESSES"):
        num_processes = _int("JAX_NUM_PROCESSES", environ["JAX_NUM_PROCESSES"])
    if process_id is None and environ.get("JAX_PROCESS_ID"):
        process_id = _int("JAX_PROCESS_ID", environ["JAX_PROCESS_ID"])
    given = [x is not None for x in (coordinator, num_processes, process_id)]
    if any(given):
        if not all(given):
            raise DistributedError("a run of several processes needs all three of --coordinator HOST:PORT, "
                                   "--num-processes N and --process-id I (or JAX_COORDINATOR_ADDRESS, "
                                   "JAX_NUM_PROCESSES and JAX_PROCESS_ID)")
        host, sep, port = coordinator.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise DistributedError(f"--coordinator {coordinator!r}: expected HOST:PORT, e.g. 127.0.0.1:12345")
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise DistributedError(f"--process-id {process_id} with --num-processes {num_processes}: "
                                   f"process ids run from 0 to {num_processes - 1}")
        return dict(coordinator=coordinator, num_processes=num_processes, process_id=process_id)
    for var, launcher in CLUSTER_VARIABLES.items():
        if environ.get(var, "1").isdigit() and int(environ.get(var, "1")) > 1:
            return dict(coordinator=None, num_processes=None, process_id=None, launcher=launcher)
    return None


def _int(name, text) -> int:
    try:
        return int(text)
    except ValueError:
        raise DistributedError(f"{name} = {text!r} is not a whole number") from None


def initialize(settings: Optional[dict], *, timeout_s: int = 120, heartbeat_s: int = 30) -> None:
    """Join the run described by ``settings`` (:func:`launch_settings`; None: one
    process, nothing to do).  Call it before anything else uses JAX.  Waits at
    most ``timeout_s`` for every process to arrive; a process silent for
    ``heartbeat_s`` is taken for dead and the others stop."""
    if settings is None:
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU devices across processes
    address = settings.get("coordinator")
    try:
        jax.distributed.initialize(coordinator_address=address, num_processes=settings.get("num_processes"),
                                   process_id=settings.get("process_id"), coordinator_bind_address=address,
                                   initialization_timeout=timeout_s, heartbeat_timeout_seconds=heartbeat_s)
    except Exception as e:  # (jax raises RuntimeError or XlaRuntimeError, with the service's message)
        where = address or f"the {settings.get('launcher')} job's first node"
        raise DistributedError(f"could not join the run's processes through the coordinator at {where} within "
                               f"{timeout_s} s: {str(e).splitlines()[0][:300]}. Start every process with the same "
                               "--coordinator and --num-processes and its own --process-id") from None


def is_main() -> bool:
    """Whether this process writes the outputs (process 0, or the only one)."""
    return jax.process_index() == 0
