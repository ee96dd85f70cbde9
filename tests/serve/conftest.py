"""Real servers over loopback HTTP (uvicorn in a background thread, httpx clients) on the
session's room localizer. Requests to two servers never overlap (one localizer)."""
from __future__ import annotations

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")
httpx = pytest.importorskip("httpx")


@pytest.fixture(scope="package")
def server(room_localizer):
    from gsplatloc.serve import ServeConfig, ServerThread, create_app

    cfg = ServeConfig(max_image_mb=1.0, warmup=False, max_queue=8, map_name="room")
    with ServerThread(create_app(room_localizer, cfg)) as srv:
        yield srv


@pytest.fixture(scope="package")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        yield c
