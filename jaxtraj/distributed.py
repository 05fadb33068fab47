"""Many hosts: a study run over several processes with ``jax.distributed``.

Every process runs the same study; :func:`jaxtraj.sweep.run` gives process
``i`` of ``n`` the chunks ``j`` with ``j % n == i`` and each writes its own
part files into the shared staging folder (:mod:`jaxtraj.parts`), waiting
for the others' parts before it goes on, so that every process holds every
table. Process 0 alone checks and locks the output folder, and writes the
results and the manifest (which records the process count). Each process
still shards its chunks over its local devices.

:func:`initialize` starts ``jax.distributed``: with no arguments it relies on
JAX's cluster auto-detection (SLURM, Open MPI, Kubernetes and the like);
otherwise it takes the coordinator's ``host:port``, the process count and
this process's id. The processes exchange small messages (process 0's
outcome of opening the folder) through the coordinator's key-value store.
"""

from __future__ import annotations

import jax

__all__ = ["initialize", "process_index", "process_count", "announce", "wait_for"]

_STARTED = False
#: how long another process waits for process 0 to open the output folder (ms)
OPEN_TIMEOUT_MS = 600_000


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               timeout_s: int = 300) -> None:
    """Start ``jax.distributed`` (before any computation).

    Args:
      coordinator: ``host:port`` of process 0's coordination service; ``None``
        with the other two ``None`` too: auto-detect the cluster.
      num_processes, process_id: this run's process count and this process's
        index in ``[0, num_processes)``.
      timeout_s: how long to wait for every process to join.
    """
    global _STARTED
    given = [coordinator is not None, num_processes is not None, process_id is not None]
    if any(given) and not all(given):
        raise ValueError("--coordinator, --num-processes and --process-id: give all three, or none of them "
                         "(then the cluster is auto-detected, e.g. under SLURM)")
    if num_processes is not None:
        if isinstance(num_processes, bool) or not isinstance(num_processes, int) or num_processes < 1:
            raise ValueError(f"--num-processes = {num_processes!r}: must be an integer >= 1")
        if isinstance(process_id, bool) or not isinstance(process_id, int) or not 0 <= process_id < num_processes:
            raise ValueError(f"--process-id = {process_id!r}: must be an integer in [0, {num_processes})")
        _check_address(coordinator)
    kw = dict(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    try:
        jax.distributed.initialize(**{k: v for k, v in kw.items() if v is not None},
                                   initialization_timeout=timeout_s)
    except (RuntimeError, ValueError) as exc:
        raise ValueError(f"jax.distributed could not start: {' '.join(str(exc).split())[:300]}") from None
    _STARTED = True


def _check_address(coordinator) -> None:
    """``host:port`` with a host and a port in [1, 65535], checked before gRPC
    sees it: given ``localhost:abc`` it crashed the process, given port 0 or
    no host it waited out the whole timeout."""
    host, sep, port = coordinator.rpartition(":") if isinstance(coordinator, str) else ("", "", "")
    if not sep or not host.strip("[]").strip() or not (port.isascii() and port.isdigit()) \
            or not 1 <= int(port) <= 65535:
        raise ValueError(f"--coordinator = {coordinator!r}: must be host:port, a host name or address and a port "
                         "in [1, 65535] (process 0's address)")


def process_index() -> int:
    return jax.process_index() if _STARTED else 0


def process_count() -> int:
    return jax.process_count() if _STARTED else 1


def _client():
    from jax._src import distributed as _d  # the coordinator's key-value store (no public API for it yet)

    return _d.global_state.client


def announce(key: str, value: str) -> None:
    """Process 0 tells the others ``value`` under ``key`` (a no-op alone)."""
    if process_count() > 1:
        _client().key_value_set(f"jaxtraj/{key}", value)


def wait_for(key: str, timeout_ms: int = OPEN_TIMEOUT_MS) -> str:
    """What process 0 announced under ``key`` (``"ok"`` alone)."""
    if process_count() == 1:
        return "ok"
    return _client().blocking_key_value_get(f"jaxtraj/{key}", timeout_ms)
