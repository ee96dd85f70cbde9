"""``gsplatloc serve --ray --replicas 2`` on the session's local Ray cluster: the same
routes and contract over real loopback HTTP through Serve's proxy."""
from __future__ import annotations

import io
import socket
import threading

import numpy as np
import pytest

pytest.importorskip("ray.serve", reason="Ray Serve is not installed: pip install 'gsplatloc[ray]'")
httpx = pytest.importorskip("httpx")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "PNG")
    return buf.getvalue()


def _form(frame):
    K = frame.camera.K
    return ({"image": (frame.name, _png(frame.load_image()), "image/png")},
            {"intrinsics": f"{K[0, 0]:.17g},{K[1, 1]:.17g},{K[0, 2]:.17g},{K[1, 2]:.17g}", "variant": "base"})


def _pose(line: str) -> np.ndarray:
    return np.array([float(v) for v in line.split()[1:]])


@pytest.fixture(scope="module")
def service(ray_cluster, room_map):
    """The service with 2 replicas of 1 thread, Serve's proxy on a free loopback port."""
    from gsplatloc.distributed.serve_ray import deploy, shutdown
    from gsplatloc.serve import ServeConfig

    cfg = ServeConfig(host="127.0.0.1", port=_free_port(), max_image_mb=1.0, map_name="room", warmup=False)
    url = deploy(room_map[1], cfg, replicas=2, threads=1)
    with httpx.Client(base_url=url, timeout=120.0) as client:
        yield url, client
    shutdown()


def test_two_replicas_answer_the_contract(service, room_scene, single_process_poses):
    from ray import serve

    url, client = service
    status = serve.status().applications["gsplatloc"].deployments["LocalizerReplica"]
    assert status.replica_states.get("RUNNING") == 2, status
    assert client.get("/v1/health").json() == {"status": "ok"}
    assert client.get("/v1/map").json()["name"] == "room"
    _, expected, _ = single_process_poses
    frame = next(f for f in room_scene.queries if f.name in expected)
    r = client.post("/v1/localize", files=_form(frame)[0], data=_form(frame)[1])
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["localized"] and body["map"] == "room"
    np.testing.assert_allclose(body["qvec"] + body["tvec"], _pose(expected[frame.name]), atol=1e-6)
    metrics = client.get("/metrics")
    assert metrics.status_code == 200 and "gsplatloc_requests_total" in metrics.text


def test_garbage_gets_a_one_line_400_and_serving_goes_on(service, room_scene):
    _, client = service
    files, data = _form(room_scene.queries[0])
    for bad_files, bad_data in (({"image": ("x.png", b"garbage", "image/png")}, data),
                                (files, {"intrinsics": "1,2,three,4"}),
                                (files, {})):
        r = client.post("/v1/localize", files=bad_files, data=bad_data)
        assert r.status_code == 400, r.text
        assert "\n" not in r.json()["error"] and r.json()["error"]
    r = client.post("/v1/localize", files=files, data=data)
    assert r.status_code == 200 and "localized" in r.json()


def test_two_concurrent_clients_never_get_each_others_answers(service, room_scene, single_process_poses):
    url, _ = service
    _, expected, _ = single_process_poses
    frames = [f for f in room_scene.queries if f.name in expected][:4]
    answers: dict = {}

    def client(k: int, mine) -> None:
        with httpx.Client(base_url=url, timeout=120.0) as c:
            for j, f in enumerate(mine * 2):
                rid = f"client{k}-{j}"
                r = c.post("/v1/localize", files=_form(f)[0], data=_form(f)[1], headers={"X-Request-ID": rid})
                answers[rid] = (f.name, r.status_code, r.json())

    threads = [threading.Thread(target=client, args=(k, frames[k::2])) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(answers) == 2 * len(frames)
    for rid, (name, status, body) in answers.items():
        assert status == 200 and body["id"] == rid, (rid, status, body)
        np.testing.assert_allclose(body["qvec"] + body["tvec"], _pose(expected[name]), atol=1e-6, err_msg=rid)


def test_a_session_stays_on_one_replica(service, room_scene):
    from gsplatloc.client import Client

    url, _ = service
    frames = room_scene.queries[:5]
    with Client(url, timeout=120.0) as c:
        states = [c.localize(f.load_image(), f.camera.K, session="walk-1")["session"] for f in frames]
    # one replica holds the session: its frame count runs on and only the first frame is new
    assert [s["frame"] for s in states] == list(range(1, len(frames) + 1)), states
    assert [s["new"] for s in states] == [True] + [False] * (len(frames) - 1)
