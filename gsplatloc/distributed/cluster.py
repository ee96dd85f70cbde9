"""The Ray cluster: connecting (``local`` starts one on this machine, anything else is
what ``ray.init(address=...)`` takes), sizing workers and their threads, and the options
every localizer actor or replica runs with.

A worker's torch and OpenMP threads are its own CPUs (``T``, the ``num_cpus`` it
reserves), never the machine's core count: N workers x T threads fill N x T CPUs.
"""
from __future__ import annotations

import logging
import os
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, Optional

from ..errors import GsplatlocError
from ..util.device import usable_cpus
from . import require_ray

#: environment variables that size a worker's thread pools (torch reads OMP's at import)
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@dataclass(frozen=True)
class WorkerShape:
    """How many workers (actors or replicas) and how many threads (CPUs) each."""

    workers: int
    """number of actors / replicas"""
    threads: int
    """torch and OpenMP threads per worker, also the CPUs it reserves"""


def shape_workers(cpus: int, largest_node: int, workers: Optional[int], threads: Optional[int]) -> WorkerShape:
    """Fill ``cpus`` CPUs: T = cpus // N when only N is given (at most a node's CPUs),
    N = cpus // T when only T is, one thread per CPU when neither is."""
    if threads is None:
        threads = 1 if workers is None else max(1, min(largest_node, cpus // workers))
    if workers is None:
        workers = max(1, cpus // threads)
    if threads > largest_node:
        raise GsplatlocError(f"--threads-per-worker {threads}: no node of the cluster has {threads} CPUs "
                             f"(the largest has {largest_node})")
    return WorkerShape(int(workers), int(threads))


def set_threads(threads: int) -> None:
    """Size this process's thread pools (in an actor, before any work)."""
    import torch

    for k in THREAD_ENV:
        os.environ[k] = str(threads)
    torch.set_num_threads(int(threads))


def actor_options(threads: int, device: str = "cpu") -> dict:
    """``.options(...)`` of a localizer actor or replica: T CPUs, T threads, one GPU for cuda."""
    opts = {"num_cpus": threads, "runtime_env": {"env_vars": {k: str(threads) for k in THREAD_ENV}}}
    if str(device).startswith("cuda"):
        opts["num_gpus"] = 1
    return opts


def cluster_cpus() -> tuple[int, int]:
    """(CPUs of the connected cluster, CPUs of its largest alive node)."""
    import ray

    total = int(ray.cluster_resources().get("CPU", 0))
    nodes = [int(n.get("Resources", {}).get("CPU", 0)) for n in ray.nodes() if n.get("Alive")]
    return max(total, 1), max(max(nodes, default=total), 1)


@contextmanager
def connect(address: str, cpus_wanted: Optional[int] = None) -> Iterator[bool]:
    """Connected to ``address`` inside the block (yields whether this call started Ray).

    An already initialised Ray (a notebook, the tests) is used as it is and left running;
    ``local`` starts a cluster of ``max(usable CPUs, cpus_wanted)`` CPUs on this machine
    and stops it after the block."""
    require_ray()
    import ray

    if ray.is_initialized():
        yield False
        return
    kw = dict(logging_level=logging.WARNING, include_dashboard=False, configure_logging=True)
    try:
        if address == "local":
            ray.init(num_cpus=max(usable_cpus(), cpus_wanted or 0), **kw)
        else:
            ray.init(address=address, **kw)
    except (ConnectionError, RuntimeError, ValueError) as e:
        msg = " ".join(str(e).split())[:300]
        raise GsplatlocError(f"--ray {address}: cannot connect to the Ray cluster ({msg})") from None
    try:
        yield True
    finally:
        ray.shutdown()
