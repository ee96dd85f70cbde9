"""The bounded queue in front of the one worker: a full queue answers 503 with
Retry-After, a request over its time limit 504, and the server keeps serving."""
from __future__ import annotations

import threading
import time

import httpx
import pytest

from serve_helpers import SlowLocalizer, form


def _wait(cond, timeout=30.0):
    t_end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < t_end, "condition not reached"
        time.sleep(0.01)


def test_full_queue_is_503_with_retry_after(room_localizer, good_queries):
    from gsplatloc.serve import ServeConfig, ServerThread, create_app

    slow = SlowLocalizer(room_localizer)
    app = create_app(slow, ServeConfig(warmup=False, max_queue=1))
    worker = app.state.worker
    files, data = form(good_queries[0], variant="coarse")
    results = {}

    def post(key):
        with httpx.Client(base_url=srv.url, timeout=60.0) as c:
            results[key] = c.post("/v1/localize", files=files, data=data, headers={"X-Request-ID": key})

    with ServerThread(app) as srv:
        slow.gate.clear()  # the worker will hold the first request
        t1 = threading.Thread(target=post, args=("first",))
        t1.start()
        _wait(lambda: worker.busy)
        t2 = threading.Thread(target=post, args=("second",))
        t2.start()
        _wait(lambda: worker.depth == 1)
        post("third")  # one running, one waiting: no room
        r = results["third"]
        assert r.status_code == 503, r.text
        assert int(r.headers["retry-after"]) >= 1 and "busy" in r.json()["error"] and r.json()["id"] == "third"
        slow.gate.set()
        t1.join(60)
        t2.join(60)
        for key in ("first", "second"):
            assert results[key].status_code == 200 and results[key].json()["id"] == key
            assert results[key].json()["localized"]
        post("after")
        assert results["after"].status_code == 200
        with httpx.Client(base_url=srv.url) as c:
            text = c.get("/metrics").text
        assert 'gsplatloc_requests_total{endpoint="/v1/localize",outcome="queue_full"} 1.0' in text


def test_request_over_its_time_limit_is_504(room_localizer, good_queries):
    from gsplatloc.serve import ServeConfig, ServerThread, create_app

    # the first request is held (gate closed) until it is answered 504, whatever the
    # machine's speed; the second, unheld one runs under a limit no machine reaches
    slow = SlowLocalizer(room_localizer)
    slow.gate.clear()
    config = ServeConfig(warmup=False, request_timeout_s=0.5)
    app = create_app(slow, config)
    files, data = form(good_queries[0], variant="coarse")
    with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=60.0) as c:
        r = c.post("/v1/localize", files=files, data=data)
        assert r.status_code == 504 and "timed out after 0.5 s" in r.json()["error"], r.text
        slow.gate.set()
        worker = app.state.worker
        _wait(lambda: not worker.busy and worker.depth == 0)  # the abandoned job ends (its answer is dropped)
        config.request_timeout_s = 600.0  # the limit is read per request
        r = c.post("/v1/localize", files=files, data=data)
        assert r.status_code == 200 and r.json()["localized"], r.text
        text = c.get("/metrics").text
    assert 'gsplatloc_requests_total{endpoint="/v1/localize",outcome="timeout"} 1.0' in text, text


def test_missing_packages_message(monkeypatch):
    import importlib.util

    from gsplatloc.errors import GsplatlocError
    from gsplatloc.serve import require_serve_packages

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "uvicorn" else real(n, *a))
    with pytest.raises(GsplatlocError, match=r"uvicorn.*pip install 'gsplatloc\[serve\]'"):
        require_serve_packages()
