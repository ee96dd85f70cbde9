"""Service latency on a generated room, over real loopback HTTP (docs/service.md, figures).

    python -m gsplatloc.serve.bench MAP SCENE [--frames 20] [--per-loop 180] [--start 0]

``SCENE`` is a generated room (``gsplatloc make-scene``) and ``MAP`` its map. Frames are
ray-cast along the scene's query loop (``--per-loop`` per loop, so about 2 cm and 2 deg
apart at 180) and sent three ways: without a session (full Coarse + Base per frame), as
one session (tracked: prior + Base + check), and sequentially as different clients would.
Prints one JSON line: medians of the server's time (``timing_s.server``), the localizer's
(``timing_s.total``) and the client's round trip, with errors against the true poses.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time


def main(argv=None) -> int:
    """Run the benchmark of the module docstring; prints one JSON line."""
    from ..data import load_scene
    from ..synthetic import render_view, room_of_scene
    from ..synthetic.generate import trajectory
    from . import ServeConfig, create_app

    args = _parse_args(argv)
    scene = load_scene(args.scene)
    seed = json.loads((scene.root / "scene.json").read_text())["seed"]
    room = room_of_scene(scene.root)
    cam = scene.queries[0].camera
    poses = trajectory(room, args.per_loop, "query", seed)[args.start: args.start + args.frames]
    frames = [(render_view(room, R, t, cam)[0], R, t) for R, t in poses]
    t0 = time.perf_counter()
    app = create_app(args.map, ServeConfig(device=args.device))
    out = {"map": app.state.map_info["name"], "num_gaussians": app.state.map_info["num_gaussians"],
           "image": [cam.width, cam.height], "frames": len(frames)}
    runs = _send_frames(app, frames, cam.K, t0, out)
    for label, rows in runs.items():
        sel = rows if label != "session" else [x for x in rows if x[0]["session"]["mode"] == "tracked"]
        block = _summary(sel)
        if label == "session":
            block["modes"] = [x[0]["session"]["mode"] for x in rows]
            label = "tracked"
        out[label] = block
    print(json.dumps(out))
    return 0


def _parse_args(argv) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m gsplatloc.serve.bench")
    ap.add_argument("map")
    ap.add_argument("scene")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--per-loop", type=int, default=180)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    return ap.parse_args(argv)


def _send_frames(app, frames, K, t0: float, out: dict) -> dict:
    """label -> [(answer, round trip s, centre error m)] for every frame, sent without a
    session and as one session; ``out["startup_s"]``: seconds from ``t0`` to serving."""
    from ..client import Client
    from . import ServerThread

    with ServerThread(app) as srv, Client(srv.url) as c:
        out["startup_s"] = round(time.perf_counter() - t0, 2)
        runs = {}
        for label, session in (("full_coarse_base", None), ("session", "bench")):
            rows = []
            for img, R, t in frames:
                t1 = time.perf_counter()
                r = c.localize(img, K, session=session)
                rt = time.perf_counter() - t1
                rows.append((r, rt, _center_error(r, R, t)))
            runs[label] = rows
    return runs


def _center_error(r: dict, R, t) -> float:
    """Distance (m) of the answer's camera centre to the true one (inf when not localized)."""
    import numpy as np

    from ..geometry import quat_to_rotmat

    if not r["localized"]:
        return float("inf")
    Re = quat_to_rotmat(np.array(r["qvec"]))
    return float(np.linalg.norm(-Re.T @ np.array(r["tvec"]) - (-R.T @ t)))


def _summary(sel: list) -> dict:
    """Medians of the localizer's, server's and round-trip times and the errors of ``sel``."""
    return {"n": len(sel),
            "localizer_total_s": _med([x[0]["timing_s"]["total"] + x[0]["timing_s"].get("verify", 0.0)
                                       for x in sel]),
            "server_s": _med([x[0]["timing_s"]["server"] for x in sel]),
            "round_trip_s": _med([x[1] for x in sel]),
            "median_error_cm": round(100 * statistics.median([x[2] for x in sel]), 3) if sel else None,
            "max_error_cm": round(100 * max(x[2] for x in sel), 3) if sel else None}


def _med(v):
    return round(statistics.median(v), 4) if v else None


if __name__ == "__main__":
    raise SystemExit(main())
