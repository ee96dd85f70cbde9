"""Localization as a service: ``gsplatloc serve MAP`` (docs/service.md).

An HTTP API (FastAPI + uvicorn) over one :class:`~gsplatloc.localize.Localizer`:

    from gsplatloc.serve import ServeConfig, create_app, run_server, ServerThread
    app = create_app("MAP", ServeConfig(variant="base"))   # an ASGI app (map loaded now)
    run_server("MAP", ServeConfig(port=8000))              # blocking, what the CLI runs
    with ServerThread(create_app(loc, cfg)) as srv:        # in the background (tests)
        print(srv.url)

Endpoints: ``POST /v1/localize``, ``GET /v1/health``, ``GET /v1/map``, ``GET /metrics``
and the OpenAPI docs at ``/docs``. One worker thread owns the localizer, a bounded
queue is in front of it (``503`` + ``Retry-After`` when full), and ``session`` ids turn
on tracking (:mod:`gsplatloc.serve.tracking`).

The service needs the ``serve`` extra (``pip install 'gsplatloc[serve]'``); without it
:func:`require_serve_packages` raises one clear :class:`~gsplatloc.errors.GsplatlocError`.
"""
from __future__ import annotations

import importlib.util

from ..errors import GsplatlocError
from .config import ServeConfig  # noqa: F401  (no third-party imports)

#: import name -> distribution name of what the service needs
SERVE_PACKAGES = {"fastapi": "fastapi", "uvicorn": "uvicorn", "multipart": "python-multipart",
                  "prometheus_client": "prometheus-client"}

__all__ = ["SERVE_PACKAGES", "ServeConfig", "ServerThread", "create_app", "require_serve_packages", "run_server"]


def require_serve_packages() -> None:
    """Raise one-line :class:`GsplatlocError` naming the missing packages and the fix."""
    missing = [dist for mod, dist in SERVE_PACKAGES.items() if importlib.util.find_spec(mod) is None]
    if missing:
        raise GsplatlocError(f"the service needs {', '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} "
                             "not installed: pip install 'gsplatloc[serve]'")


def __getattr__(name: str):
    if name in ("create_app", "run_server", "ServerThread"):
        require_serve_packages()
        from . import app, server

        return {"create_app": app.create_app, "run_server": server.run_server,
                "ServerThread": server.ServerThread}[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
