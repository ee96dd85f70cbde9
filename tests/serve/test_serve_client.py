"""gsplatloc.client against the real server: paths, arrays, bytes, priors, errors."""
from __future__ import annotations

import numpy as np
import pytest

from serve_helpers import encode, response_errors


def test_client_localizes_paths_and_arrays(server, good_queries, tmp_path):
    from gsplatloc.client import Client

    f = good_queries[-1]
    img = f.load_image()
    path = tmp_path / "q.jpg"
    path.write_bytes(encode(img, "JPEG", quality=95))
    with Client(server.url) as c:
        assert c.health() == {"status": "ok"}
        assert c.map_info()["num_gaussians"] > 0
        for source, K in ((path, f.camera.K), (img, (f.camera.fx, f.camera.fy, f.camera.cx, f.camera.cy)),
                          (encode(img), f"{f.camera.fx},{f.camera.fy},{f.camera.cx},{f.camera.cy}")):
            r = c.localize(source, K, request_id="client-1")
            assert r["localized"] and r["id"] == "client-1", r
            dt, dr = response_errors(r, f.R, f.t)
            assert dt < 0.03 and dr < 0.6, (dt, dr)
        R, t = Client.pose(r)
        r2 = c.localize(img, f.camera.K, variant="base", prior=(R, t))
        assert r2["localized"], r2
        dt, dr = response_errors(r2, f.R, f.t)
        assert dt < 0.03 and dr < 0.6, (dt, dr)  # as Base in test_serve_api.py: 0.6 deg per 3 cm


def test_client_raises_service_errors(server, good_queries):
    from gsplatloc.client import Client, ServiceError

    f = good_queries[-1]
    with Client(server.url) as c:
        with pytest.raises(ServiceError) as e:
            c.localize(b"not an image", f.camera.K)
        assert e.value.status == 400 and "not an image" in e.value.message
        with pytest.raises(ServiceError) as e:
            c.localize(f.load_image(), f.camera.K, variant="nope")
        assert e.value.status == 400 and "variant" in e.value.message
        assert c.localize(np.ascontiguousarray(f.load_image()), f.camera.K)["localized"]
