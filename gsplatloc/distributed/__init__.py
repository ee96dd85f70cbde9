"""Beyond one machine: batch localization and the service on a Ray cluster (``--ray``).

    gsplatloc localize MAP SCENE --out POSES.txt --ray local --workers 2 --threads-per-worker 1
    gsplatloc evaluate MAP SCENE --ray auto --workers 8
    gsplatloc serve MAP --ray --replicas 2

:mod:`.cluster` connects to (or starts) the cluster and sizes the workers' threads,
:mod:`.batch` streams queries to a pool of localizer actors, :mod:`.serve_ray` deploys
the FastAPI app of :mod:`gsplatloc.serve` on Ray Serve (:mod:`.replica`). Ray is an
optional extra (``pip install 'gsplatloc[ray]'``), imported only when ``--ray`` is given.
"""
from __future__ import annotations

import importlib.util

from ..errors import GsplatlocError

RAY_HINT = "--ray needs the ray extra: pip install 'gsplatloc[ray]'"


def require_ray(serve: bool = False) -> None:
    """Raise a one-line :class:`GsplatlocError` naming the extra when Ray (or Ray Serve) is missing."""
    if importlib.util.find_spec("ray") is None:
        raise GsplatlocError(RAY_HINT)
    if serve and importlib.util.find_spec("ray.serve") is None:
        raise GsplatlocError(RAY_HINT)
