"""Sessions over real HTTP: a camera moving along the generated room's query trajectory is
tracked (constant-velocity prior + Base + photometric check), a jump loses the track and
relocalizes with Coarse, sessions expire after their TTL and are bounded in number."""
from __future__ import annotations

import numpy as np
import pytest

from gsplatloc.geometry import quat_to_rotmat
from serve_helpers import form, pose_error, response_errors, session_walk


@pytest.fixture(scope="module")
def walk(room_scene, good_queries):
    """Frames ray-cast along the scene's query loop, sampled densely (about 2 cm and 2 deg
    apart), starting at a query the map localizes: ([(image, R, t)] x 6, K, jump) where
    ``jump`` is another such query more than 0.5 m away."""
    frames, K, jump = session_walk(room_scene, good_queries)
    assert jump is not None, "no second query more than 0.5 m away"
    return frames, K, jump


def _post(client, img, K, **fields):
    files, data = form(img, K, **fields)
    r = client.post("/v1/localize", files=files, data=data)
    assert r.status_code == 200, r.text
    return r.json()


def test_session_tracks_a_moving_camera_and_relocalizes_after_a_jump(client, walk, room_localizer, monkeypatch):
    frames, K, jump = walk
    priors = []  # the prior poses the server tracks from, in order
    localize = room_localizer.localize

    def spy(*a, **kw):
        if kw.get("prior") is not None:
            priors.append(kw["prior"])
        return localize(*a, **kw)

    monkeypatch.setattr(room_localizer, "localize", spy)
    modes, errs, poses = [], [], []
    for img, R, t in frames[:6]:
        body = _post(client, img, K, session="walk-1")
        assert body["localized"], body
        modes.append(body["session"]["mode"])
        errs.append(response_errors(body, R, t))
        poses.append((quat_to_rotmat(np.array(body["qvec"])), np.array(body["tvec"])))
    monkeypatch.undo()
    assert modes == ["relocalized"] + ["tracked"] * 5, modes
    assert len(priors) == 5
    # constant velocity: each prior is one more step of the motion between the last two
    # answers (as far and as turned from the last answer as it was from the one before)
    for k in range(2, 6):
        step = pose_error(*poses[k - 1], *poses[k - 2])
        ahead = pose_error(*priors[k - 1], *poses[k - 1])
        assert step[0] > 0.005 and abs(ahead[0] - step[0]) < 1e-4 and abs(ahead[1] - step[1]) < 1e-2, (k, step, ahead)
    # 14 builds (seeds 0-1 x scalar/avx2/avx512, seed 2 x avx512; 1-2 threads;
    # benchmarks/trained_map_margins.py "session_walk"): the median frame
    # 0.46-1.07 cm / 0.07-0.19 deg, the worst 1.10-1.58 cm / 0.19-0.29 deg; limits 2 cm /
    # 0.4 deg and 8 cm / 2 deg
    assert np.median([e[0] for e in errs]) < 0.02 and np.median([e[1] for e in errs]) < 0.4, errs
    assert all(dt < 0.08 and dr < 2.0 for dt, dr in errs), errs
    first = _post(client, frames[0][0], K, session="walk-1-check")
    assert first["session"]["new"] and first["session"]["relocalize_reason"] == "new session"
    # the camera jumps across the room: the predicted pose's confidence is low, Coarse relocalizes
    img, R, t = jump.load_image(), jump.R, jump.t
    body = _post(client, img, K, session="walk-1")
    s = body["session"]
    assert s["mode"] == "relocalized" and "tracking failed" in s["relocalize_reason"], s
    assert s["track_confidence"] < s["track_threshold"]
    assert body["localized"], body
    dt, dr = response_errors(body, R, t)
    # 0.55-1.34 cm / 0.08-0.26 deg (the 14 builds; limits 3 cm / 0.6 deg)
    # except seed 1 / scalar / 1 thread(s), which relocalizes 105 cm off (an open defect)
    assert dt < 0.03 and dr < 0.6, (dt, dr)
    assert s["frame"] == 7 and s["tracked_frames"] == 5 and s["relocalized_frames"] == 2
    # the history restarted at the jump: the next frame near it is tracked again
    # (0.74-2.26 cm / 0.11-0.42 deg, the 14 builds; limits 4 cm / 0.8 deg)
    body = _post(client, img, K, session="walk-1")
    assert body["session"]["mode"] == "tracked", body["session"]
    dt, dr = response_errors(body, R, t)
    assert dt < 0.04 and dr < 0.8, (dt, dr)
    text = client.get("/metrics").text
    assert 'gsplatloc_session_frames_total{mode="tracked"}' in text


def test_sessions_expire(room_localizer, walk):
    import httpx

    from gsplatloc.serve import ServeConfig, ServerThread, create_app

    frames, K, _ = walk
    now = [100.0]  # the server's session clock, in seconds, moved by the test
    app = create_app(room_localizer, ServeConfig(warmup=False, session_ttl_s=60.0), clock=lambda: now[0])
    with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=60.0) as c:
        img = frames[0][0]
        assert _post(c, img, K, session="a", variant="coarse")["session"]["new"]
        assert "gsplatloc_sessions_active 1.0" in c.get("/metrics").text
        now[0] += 60.0  # exactly the TTL since "a" was last seen: still alive
        b = _post(c, frames[1][0], K, session="a")
        assert not b["session"]["new"] and b["session"]["mode"] == "tracked" and b["session"]["frame"] == 2
        now[0] += 60.5  # longer than the TTL
        assert "gsplatloc_sessions_active 0.0" in c.get("/metrics").text and app.state.sessions.expired == 1
        b = _post(c, frames[2][0], K, session="a", variant="coarse")
        assert b["session"]["new"] and b["session"]["mode"] == "relocalized" and b["session"]["frame"] == 1
        assert b["session"]["relocalize_reason"] == "new session"
        assert app.state.sessions.expired == 1


def test_session_store_bound_and_ttl():
    from gsplatloc.serve.tracking import SessionStore

    now = [0.0]
    store = SessionStore(ttl_s=10.0, max_sessions=2, clock=lambda: now[0])
    a, new = store.get("a")
    assert new and store.get("a") == (a, False)
    now[0] = 1.0
    store.get("b")
    now[0] = 2.0
    store.get("a")  # "a" is now the most recently seen
    store.get("c")  # beyond the bound: "b", the least recently seen, goes
    assert len(store) == 2 and store.evicted == 1 and store.get("a")[1] is False
    now[0] = 12.5  # "a" (seen at 2.0) and "c" (2.0) are past the TTL
    assert len(store) == 0 and store.expired == 2
    assert store.get("c")[1] is True
