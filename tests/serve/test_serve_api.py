"""POST /v1/localize over real HTTP: poses against ground truth, the other endpoints,
every bad input answered 4xx with one line (and the server keeps serving), concurrent
clients never get each other's answers."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from serve_helpers import encode, form, intrinsics, png_header_only, response_errors


def test_localize_returns_the_true_pose(client, good_queries):
    for f in good_queries[:2]:
        files, data = form(f)
        r = client.post("/v1/localize", files=files, data=data, headers={"X-Request-ID": f"gt-{f.name}"})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["id"] == r.headers["x-request-id"] == f"gt-{f.name}"
        assert body["localized"] and body["reason"] is None and body["session"] is None
        assert body["map"] == "room" and body["variant"] == "base"
        assert body["image_size"] == [f.camera.width, f.camera.height]
        q = np.array(body["qvec"])
        assert abs(np.linalg.norm(q) - 1) < 1e-6 and q[0] >= 0 and len(body["tvec"]) == 3
        dt, dr = response_errors(body, f.R, f.t)
        # Base: under 3 cm by the choice of queries, 0.16-0.27 deg at most (10 of the 14
        # builds of the comments below) and 36-165 inliers at fewest (12 of them;
        # benchmarks/trained_map_margins.py "served_base"); limits 0.6 deg, 20 inliers
        assert dt < 0.03 and dr < 0.6, (f.name, dt, dr)
        assert body["num_inliers"] >= 20
        assert {"features", "matching", "pnp", "render", "refine", "total", "decode", "queue", "server"} <= \
            set(body["timing_s"])


def test_jpeg_and_variants(client, good_queries):
    f = good_queries[1]
    # 14 builds (seeds 0-1 x scalar/avx2/avx512, seed 2 x avx512; 1-2 threads;
    # benchmarks/trained_map_margins.py "jpeg"): Coarse 0.45-8.63 cm /
    # 0.10-1.92 deg, Fine 0.45-1.40 cm / 0.09-0.26 deg
    for variant, tol, tol_deg in (("coarse", 0.15, 3.0), ("fine", 0.03, 0.6)):
        files, data = form(f, fmt="JPEG", variant=variant)
        files["image"] = ("q.jpg", encode(f.load_image(), "JPEG", quality=95), "image/jpeg")
        body = client.post("/v1/localize", files=files, data=data).json()
        assert body["localized"] and body["variant"] == variant, body
        dt, dr = response_errors(body, f.R, f.t)
        assert dt < tol and dr < tol_deg, (variant, dt, dr)


def test_prior_is_refined(client, good_queries):
    from gsplatloc.geometry import rotation_from_axis_angle, rotmat_to_quat

    f = good_queries[0]
    R0 = rotation_from_axis_angle(np.array([0.0, 0.03, 0.0])) @ f.R
    C0 = f.center + np.array([0.05, -0.03, 0.02])
    t0 = -R0 @ C0
    files, data = form(f, qvec=",".join(map(str, rotmat_to_quat(R0))), tvec=",".join(map(str, t0)))
    body = client.post("/v1/localize", files=files, data=data).json()
    assert body["localized"], body
    assert body["timing_s"]["features"] == 0.0  # no keypoints: the prior replaced Coarse
    dt, dr = response_errors(body, f.R, f.t)
    # from 6.2 cm / 1.7 deg off: 0.30-0.75 cm / 0.05-0.13 deg (12 of the 14 builds,
    # benchmarks/trained_map_margins.py "served_base"); limits 2.5 cm / 0.6 deg
    assert dt < 0.025 and dr < 0.6, (dt, dr)


def test_not_localized_is_200_with_a_reason(client, room_scene):
    f = room_scene.queries[0]
    noise = np.random.default_rng(0).integers(0, 256, (192, 256, 3), dtype=np.uint8)
    body = client.post("/v1/localize", files={"image": ("n.png", encode(noise), "image/png")},
                       data={"intrinsics": intrinsics(f.camera.K)}).json()
    assert body["localized"] is False and body["qvec"] is None and body["tvec"] is None and body["center"] is None
    assert body["reason"]


def test_health_map_docs_metrics(client, room_map):
    assert client.get("/v1/health").json() == {"status": "ok"}
    m = client.get("/v1/map").json()
    gm, folder = room_map
    assert m["num_gaussians"] == len(gm) and m["units"] == "metres" and m["descriptor"] == "xfeat"
    assert m["format_version"] >= 1 and m["name"] == "room" and len(m["id"]) == 16
    assert m["training"]["iterations"] == 400 and "psnr" in m["training"]["query_views"]
    docs = client.get("/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()
    api = client.get("/openapi.json").json()
    schema = api["paths"]["/v1/localize"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    ref = schema["$ref"].split("/")[-1]
    props = api["components"]["schemas"][ref]["properties"]
    assert {"image", "intrinsics", "variant", "qvec", "tvec", "session"} <= set(props)
    text = client.get("/metrics").text
    for needle in ('gsplatloc_requests_total{endpoint="/v1/localize",outcome="localized"}',
                   'gsplatloc_stage_seconds_count{stage="features"}', "gsplatloc_queue_depth ",
                   "gsplatloc_request_seconds_count", "gsplatloc_sessions_active "):
        assert needle in text, needle


def test_unknown_path_is_json_404(client):
    r = client.get("/v1/nope")
    assert r.status_code == 404 and "error" in r.json()


def _bad_cases(f):
    img = f.load_image()
    png = encode(img)
    jpg = encode(img, "JPEG", quality=90)
    K = intrinsics(f.camera.K)
    good_prior = {"qvec": "1,0,0,0", "tvec": "0,0,0"}
    return [
        ("not an image", {"image": ("a.png", b"this is not an image at all", "image/png")}, {"intrinsics": K},
         400, "not an image"),
        ("truncated jpeg", {"image": ("t.jpg", jpg[: len(jpg) // 2], "image/jpeg")}, {"intrinsics": K},
         400, "truncated"),
        ("empty file", {"image": ("e.png", b"", "image/png")}, {"intrinsics": K}, 400, "empty"),
        ("bomb header 108 MP", {"image": ("b.png", png_header_only(12000, 9000), "image/png")}, {"intrinsics": K},
         413, "too large"),
        ("bomb header 900 MP", {"image": ("b.png", png_header_only(30000, 30000), "image/png")}, {"intrinsics": K},
         413, "too large"),
        ("over max-image-mb (counted)", {"image": ("big.png", png + b"\0" * 1_200_000, "image/png")},
         {"intrinsics": K}, 413, "max-image-mb"),
        ("over max body (content-length)", {"image": ("huge.png", b"\0" * 3_000_000, "image/png")},
         {"intrinsics": K}, 413, "larger than"),
        ("gif", {"image": ("g.gif", encode(img, "GIF"), "image/gif")}, {"intrinsics": K}, 415, "GIF"),
        ("missing image", None, {"intrinsics": K}, 400, "image"),
        ("missing intrinsics", {"image": ("q.png", png, "image/png")}, {}, 400, "intrinsics"),
        ("negative focal", {"image": ("q.png", png, "image/png")}, {"intrinsics": "-200,200,128,96"}, 400, "focal"),
        ("negative principal point", {"image": ("q.png", png, "image/png")}, {"intrinsics": "200,200,-1,96"},
         400, "principal point"),
        ("NaN intrinsics", {"image": ("q.png", png, "image/png")}, {"intrinsics": "nan,200,128,96"}, 400, "finite"),
        ("3 intrinsics", {"image": ("q.png", png, "image/png")}, {"intrinsics": "200,128,96"}, 400, "4 comma"),
        ("text intrinsics", {"image": ("q.png", png, "image/png")}, {"intrinsics": "fx,fy,cx,cy"}, 400, "numbers"),
        ("principal point outside", {"image": ("q.png", png, "image/png")}, {"intrinsics": "200,200,900,96"},
         400, "outside"),
        ("unknown variant", {"image": ("q.png", png, "image/png")}, {"intrinsics": K, "variant": "superfine"},
         400, "variant"),
        ("qvec of 3", {"image": ("q.png", png, "image/png")}, {"intrinsics": K, **good_prior, "qvec": "1,0,0"},
         400, "qvec"),
        ("zero qvec", {"image": ("q.png", png, "image/png")}, {"intrinsics": K, **good_prior, "qvec": "0,0,0,0"},
         400, "zero norm"),
        ("tvec of 2", {"image": ("q.png", png, "image/png")}, {"intrinsics": K, **good_prior, "tvec": "0,0"},
         400, "tvec"),
        ("qvec without tvec", {"image": ("q.png", png, "image/png")}, {"intrinsics": K, "qvec": "1,0,0,0"},
         400, "both"),
        ("bad session id", {"image": ("q.png", png, "image/png")}, {"intrinsics": K, "session": "a b/c"},
         400, "session"),
    ]


def test_bad_inputs_are_4xx_and_the_server_keeps_serving(client, good_queries):
    f = good_queries[-1]
    good_files, good_data = form(f, variant="coarse")
    for what, files, data, status, needle in _bad_cases(f):
        r = client.post("/v1/localize", files=files, data=data) if files else client.post("/v1/localize", data=data)
        assert r.status_code == status, (what, r.status_code, r.text)
        err = r.json()["error"]
        assert "\n" not in err and needle.lower() in err.lower(), (what, err)
        assert r.json()["id"] == r.headers["x-request-id"]
        ok = client.post("/v1/localize", files=good_files, data=good_data)
        assert ok.status_code == 200 and ok.json()["localized"], (what, ok.text)
    r = client.post("/v1/localize", files=good_files, data=good_data, headers={"X-Request-ID": "no spaces allowed"})
    assert r.status_code == 400 and "X-Request-ID" in r.json()["error"]
    text = client.get("/metrics").text
    assert 'gsplatloc_requests_total{endpoint="/v1/localize",outcome="too_large"} 4.0' in text
    assert "gsplatloc_requests_total{endpoint=\"/v1/localize\",outcome=\"bad_request\"}" in text


def test_concurrent_clients_get_their_own_answers(server, good_queries):
    import httpx

    frames = good_queries
    centres = np.array([f.center for f in frames])
    assert np.min([np.linalg.norm(a - b) for i, a in enumerate(centres) for b in centres[i + 1:]]) > 0.1
    jobs = [(i, r) for r in range(2) for i in range(len(frames))]

    def one(job):
        i, r = job
        files, data = form(frames[i])
        with httpx.Client(base_url=server.url, timeout=60.0) as c:
            resp = c.post("/v1/localize", files=files, data=data, headers={"X-Request-ID": f"q{i}-r{r}"})
        return i, r, resp

    with ThreadPoolExecutor(len(frames)) as ex:
        answers = list(ex.map(one, jobs))
    for i, r, resp in answers:
        assert resp.status_code == 200, resp.text
        body = resp.json()
        assert body["id"] == resp.headers["x-request-id"] == f"q{i}-r{r}"
        assert body["localized"], body
        d = np.linalg.norm(centres - np.array(body["center"]), axis=1)
        assert int(np.argmin(d)) == i and d[i] < 0.05, (i, d)  # its own image's pose, not another's
