"""``gsplatloc serve MAP --ray``: the service's replicas on Ray Serve, behind Serve's HTTP
proxy on ``host:port`` (docs/service.md#scaling-out).

    with connect("local"):
        url = deploy("MAP", ServeConfig(port=8000), replicas=2, threads=1)
        ...                                   # http://127.0.0.1:8000/v1/localize
        shutdown()

Metrics: every replica keeps the app's own Prometheus registry, so ``GET /metrics``
through the proxy answers for the one replica that serves it; the fleet's figures
(requests, errors, latency and queue length per deployment and replica) come from
Ray's metrics export, which Prometheus scrapes on every node.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

from ..serve.config import ServeConfig
from . import require_ray
from .cluster import cluster_cpus, connect, shape_workers

APP_NAME = "gsplatloc"


def deploy(map_path: Path, config: ServeConfig, replicas: Optional[int] = None,
           autoscale: Optional[tuple[int, int]] = None, threads: Optional[int] = None) -> str:
    """Start Serve's proxy on ``config.host:config.port`` and deploy the service (returns
    when every replica has loaded the map and warmed up); the service's URL."""
    require_ray(serve=True)
    from ray import serve

    from .replica import bind, deployment_options

    n = autoscale[1] if autoscale is not None else (replicas or 1)
    shape = shape_workers(*cluster_cpus(), n, threads)
    serve.start(http_options={"host": config.host, "port": config.port})
    opts = deployment_options(shape.threads, replicas, autoscale, config, config.device)
    serve.run(bind(str(Path(map_path).resolve()), config, shape.threads, opts), name=APP_NAME,
              route_prefix="/", blocking=False)
    host = f"[{config.host}]" if ":" in config.host else config.host
    return f"http://{host}:{config.port}"


def shutdown() -> None:
    """Remove the application and stop Serve (the Ray cluster stays)."""
    from ray import serve

    serve.shutdown()


def run_on_ray(map_path: Path, config: ServeConfig, address: str, replicas: Optional[int] = None,
               autoscale: Optional[tuple[int, int]] = None, threads: Optional[int] = None) -> None:
    """Deploy and serve until Ctrl-C / SIGTERM (``gsplatloc serve --ray``)."""
    from ..util.signals import stop_on_signals

    with connect(address, (replicas or (autoscale[1] if autoscale else 1)) * (threads or 1)):
        try:
            url = deploy(map_path, config, replicas, autoscale, threads)
            scale = f"autoscale {autoscale[0]}:{autoscale[1]}" if autoscale else f"{replicas or 1} replicas"
            print(f"serving {Path(map_path).name} on Ray Serve at {url} ({scale}); API docs at /docs", flush=True)
            stop_on_signals()  # kill / a service manager stops it as Ctrl-C does
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            shutdown()
