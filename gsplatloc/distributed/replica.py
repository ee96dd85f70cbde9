"""The Ray Serve deployment of the service: the FastAPI app of :mod:`gsplatloc.serve`
(``serve.ingress``), one per replica, each with its own localizer worker and queue.

Sessions: a request that carries the header ``serve_multiplexed_model_id: <session id>``
(:class:`gsplatloc.client.Client` sends it with every session frame) is routed by Serve's
model multiplexing to the replica that holds that session's tracking state; the replica
registers the id as one of its "models" on the first frame. Without the header a session's
frames may reach different replicas, each of which tracks it on its own (the first frame on
a replica relocalizes).

``build_app(args)`` is the application builder a Serve config file names
(``import_path: gsplatloc.distributed.replica:build_app``; deploy/kuberay/rayservice.yaml).
This module imports Ray: import it only after :func:`gsplatloc.distributed.require_ray`.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

from ray import serve

from ..serve.config import ServeConfig
from .cluster import set_threads

MAX_SESSIONS_PER_REPLICA = 10_000  # session ids a replica keeps registered for routing


@serve.deployment(name="LocalizerReplica")
@serve.ingress()
class LocalizerReplica:
    """One replica: ``threads`` torch threads, the map at ``map_path`` (every node reads it)."""

    def __init__(self, map_path: str, config: ServeConfig, threads: int):
        set_threads(threads)
        self.map_path = map_path
        self.config = dataclasses.replace(config, torch_threads=threads)

    def __serve_build_asgi_app__(self):
        from ..serve.app import create_app

        app = create_app(self.map_path, self.config)

        @app.middleware("http")
        async def sticky_sessions(request, call_next):
            sid = serve.get_multiplexed_model_id()
            if sid:
                await self._session(sid)  # this replica now attracts the session's frames
            return await call_next(request)

        return app

    @serve.multiplexed(max_num_models_per_replica=MAX_SESSIONS_PER_REPLICA)
    async def _session(self, session_id: str) -> str:
        return session_id


def deployment_options(threads: int, replicas: Optional[int], autoscale: Optional[tuple[int, int]],
                       config: ServeConfig, device: str = "cpu") -> dict:
    """``LocalizerReplica.options(...)``: a fixed number of replicas or Serve's autoscaling
    (target: one request running and one waiting per replica), T CPUs each."""
    from .cluster import actor_options

    opts: dict = {"ray_actor_options": actor_options(threads, device),
                  # the app's own queue answers 503 beyond max_queue; Serve's limit is above it
                  "max_ongoing_requests": config.max_queue + 2}
    if autoscale is not None:
        opts["autoscaling_config"] = {"min_replicas": autoscale[0], "max_replicas": autoscale[1],
                                      "initial_replicas": max(autoscale[0], 1), "target_ongoing_requests": 2}
    else:
        opts["num_replicas"] = replicas or 1
    return opts


def bind(map_path: str, config: ServeConfig, threads: int, options: Optional[dict] = None):
    """The Serve application (bound deployment) of the service over ``map_path``."""
    dep = LocalizerReplica.options(**options) if options else LocalizerReplica
    return dep.bind(map_path, config, threads)


def build_app(args: dict):
    """Application builder of a Serve config: ``args`` = {"map": path, "threads": T, and any
    :class:`ServeConfig` field (variant, max_queue, ...)}; replicas and CPUs come from the
    config's ``deployments`` section."""
    args = dict(args)
    map_path = str(args.pop("map"))
    threads = int(args.pop("threads", 1))
    fields = {f.name for f in dataclasses.fields(ServeConfig)}
    unknown = sorted(set(args) - fields)
    if unknown:
        raise ValueError(f"unknown gsplatloc serve args {unknown}; known: map, threads, {sorted(fields)}")
    return bind(map_path, ServeConfig(**args), threads)
