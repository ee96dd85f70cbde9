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


@pytest.fixture(scope="package")
def good_queries(room_localized, room_scene):
    """The scene's query frames that the localizer itself (no server) localizes with Base
    within 3 cm: the service is checked on those (a short-trained map may miss a few)."""
    from serve_helpers import base_localized_queries

    good = base_localized_queries(room_localized, room_scene, 0.03)
    assert len(good) >= 3, f"only {len(good)} of {len(room_scene.queries)} queries localize directly"
    return good
