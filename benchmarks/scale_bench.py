"""Throughput of batch localization and of the service on Ray, against one process.

    .venv/bin/python benchmarks/scale_bench.py MAP SCENE --part single|batch|serve|memory
        [--queries 200] [--requests 80] [--clients 4] [--memory-map NAME=MAP ...]
        [--out benchmarks/results/cpu/scale_bench.json]

Each ``--part`` adds its block to the JSON file ``--out`` (run them one after the other):

- ``single``: one process (``localize_query``, the CLI's loop) at 1 and 2 torch threads,
  each in a fresh process: ``queries_per_s`` and ``s_per_query`` over ``--queries``
  queries (the scene's queries repeated) after one warm-up pass;
- ``batch``: a local Ray cluster (its start-up timed apart: ``cluster_start_s``), then
  pools of 1 x 1, 2 x 1 and 1 x 2 workers x threads (``pool_start_s``: every actor has
  loaded the map), each timed over the same queries after a warm-up pass; the overhead
  per query is Ray's time per query at 1 x 1 less the single process's at 1 thread, and
  less the actors' own localization time (``timing.total``);
- ``serve``: ``gsplatloc serve`` (2 threads, its own process) and Serve on Ray with 1 and
  2 replicas of 1 thread: ``--requests`` POST /v1/localize from ``--clients`` concurrent
  clients over loopback HTTP (PNG uploads of the scene's queries): requests/s, p50 / p95
  latency (seconds), and each replica's resident memory (VmRSS) after the run;
- ``memory``: the resident memory of one replica serving each ``NAME=MAP`` (after 3 requests).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="scale_bench.py")
    ap.add_argument("map", type=Path)
    ap.add_argument("scene", type=Path)
    ap.add_argument("--part", choices=("single", "batch", "serve", "memory"), required=True)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--requests", type=int, default=80)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--memory-map", action="append", default=[], metavar="NAME=MAP")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "cpu" / "scale_bench.json")
    ap.add_argument("--_single-threads", dest="single_threads", type=int, default=None, help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def _items(scene_dir: Path, n: int) -> list:
    """(name, load, get_K) of the scene's queries, repeated to ``n`` (names made unique)."""
    from gsplatloc.data import load_scene

    frames = load_scene(scene_dir.resolve()).queries
    return [(f"{i:04d}_{f.name}", f.load_image, (lambda f=f: f.camera.K))
            for i, f in ((i, frames[i % len(frames)]) for i in range(n))]


# ---------------------------------------------------------------------- single process
def _single_worker(args) -> dict:
    """In a fresh process at ``args.single_threads`` threads: steady-state time per query."""
    from gsplatloc.distributed.cluster import set_threads

    set_threads(args.single_threads)
    from gsplatloc.localize import Localizer
    from gsplatloc.localize.batch import localize_query

    loc = Localizer(args.map, device="cpu")
    items = _items(args.scene, args.queries)
    warm = len({it[0].split("_", 1)[1] for it in items})
    for it in items[:warm]:
        localize_query(loc, *it, "base")
    t0 = time.perf_counter()
    res = [localize_query(loc, *it, "base") for it in items]
    dt = time.perf_counter() - t0
    return {"threads": args.single_threads, "queries": len(items), "localized": sum(r.localized for r in res),
            "wall_s": dt, "s_per_query": dt / len(items), "queries_per_s": len(items) / dt}


def part_single(args) -> dict:
    out = {}
    for t in (1, 2):
        env = {**os.environ, "OMP_NUM_THREADS": str(t)}
        cmd = [sys.executable, __file__, str(args.map), str(args.scene), "--part", "single",
               "--queries", str(args.queries), "--_single-threads", str(t)]
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        out[f"{t}_threads"] = json.loads(r.stdout.strip().splitlines()[-1])
        print(out[f"{t}_threads"], flush=True)
    return out


# ---------------------------------------------------------------------- Ray batch
def part_batch(args) -> dict:
    import logging

    import ray

    from gsplatloc.distributed.batch import LocalizerPool
    from gsplatloc.distributed.cluster import WorkerShape

    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    out = {"cluster_start_s": time.perf_counter() - t0}
    items = _items(args.scene, args.queries)
    warm = items[: len({it[0].split("_", 1)[1] for it in items})]
    for w, t in ((1, 1), (2, 1), (1, 2)):
        t1 = time.perf_counter()
        pool = LocalizerPool(args.map, WorkerShape(w, t), device="cpu")
        pool.wait_ready()
        block = {"workers": w, "threads": t, "pool_start_s": time.perf_counter() - t1}
        pool.localize(warm, "base", progress=False)
        t2 = time.perf_counter()
        res = pool.localize(items, "base", progress=False)
        dt = time.perf_counter() - t2
        pool.close()
        busy = sum(r.timing.get("total", 0.0) for r in res)
        block.update(queries=len(res), localized=sum(r.localized for r in res), wall_s=dt,
                     s_per_query=dt / len(res), queries_per_s=len(res) / dt,
                     actor_localize_s_per_query=busy / len(res),
                     overhead_s_per_query=(dt * w - busy) / len(res))
        out[f"{w}x{t}"] = block
        print(block, flush=True)
    ray.shutdown()
    return out


# ---------------------------------------------------------------------- service
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _uploads(scene_dir: Path) -> list:
    import io

    from PIL import Image

    from gsplatloc.data import load_scene

    out = []
    for f in load_scene(scene_dir).queries:
        buf = io.BytesIO()
        Image.fromarray(f.load_image()).save(buf, "PNG")
        K = f.camera.K
        out.append((f.name, buf.getvalue(), f"{K[0, 0]:.17g},{K[1, 1]:.17g},{K[0, 2]:.17g},{K[1, 2]:.17g}"))
    return out


def _load_test(url: str, uploads: list, requests: int, clients: int) -> dict:
    """``requests`` POSTs from ``clients`` threads (after one warm-up request per client)."""
    import httpx

    lat, codes, lock = [], [], threading.Lock()
    counter = iter(range(requests))

    def client(k: int) -> None:
        with httpx.Client(base_url=url, timeout=300.0) as c:
            def post(j: int):
                name, data, intr = uploads[j % len(uploads)]
                t = time.perf_counter()
                r = c.post("/v1/localize", files={"image": (name, data, "image/png")}, data={"intrinsics": intr})
                return time.perf_counter() - t, r.status_code

            post(k)
            barrier.wait()
            for j in counter:
                dt, code = post(j)
                with lock:
                    lat.append(dt)
                    codes.append(code)

    barrier = threading.Barrier(clients + 1)
    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for th in threads:
        th.start()
    barrier.wait()
    t0 = time.perf_counter()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    lat.sort()
    return {"requests": len(lat), "ok": codes.count(200), "clients": clients, "wall_s": wall,
            "requests_per_s": len(lat) / wall, "p50_s": lat[len(lat) // 2],
            "p95_s": lat[min(len(lat) - 1, int(0.95 * len(lat)))]}


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _replica_pids() -> list[int]:
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if "ServeReplica:gsplatloc" in cmd:
                pids.append(int(p.name))
    return pids


def _wait_http(url: str, timeout: float = 300.0) -> None:
    import httpx

    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            if httpx.get(url + "/v1/health", timeout=5.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"{url} did not come up")


def part_serve(args) -> dict:
    uploads = _uploads(args.scene)
    port = _free_port()
    cli = str(Path(sys.executable).with_name("gsplatloc"))
    proc = subprocess.Popen([cli, "serve", str(args.map), "--port", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_http(f"http://127.0.0.1:{port}")
        out = {"plain_2_threads": _load_test(f"http://127.0.0.1:{port}", uploads, args.requests, args.clients)}
        out["plain_2_threads"]["rss_mb"] = _rss_mb(proc.pid)
    finally:
        proc.terminate()
        proc.wait(30)
    print(out, flush=True)
    out.update(_ray_serve_runs(args, uploads))
    return out


def _ray_serve_runs(args, uploads) -> dict:
    import logging

    import ray

    from gsplatloc.distributed.serve_ray import deploy, shutdown
    from gsplatloc.serve import ServeConfig

    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    out = {}
    for n in (1, 2):
        t0 = time.perf_counter()
        url = deploy(args.map, ServeConfig(port=_free_port()), replicas=n, threads=1)
        start = time.perf_counter() - t0
        block = _load_test(url, uploads, args.requests, args.clients)
        block.update(replicas=n, threads=1, deploy_s=start, replica_rss_mb=[_rss_mb(p) for p in _replica_pids()])
        out[f"ray_{n}x1"] = block
        print(block, flush=True)
        shutdown()
    ray.shutdown()
    return out


def part_memory(args) -> dict:
    import logging

    import httpx
    import ray

    from gsplatloc.distributed.serve_ray import deploy, shutdown
    from gsplatloc.serve import ServeConfig

    uploads = _uploads(args.scene)
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    out = {}
    for spec in [f"room={args.map}", *args.memory_map]:
        name, _, path = spec.partition("=")
        url = deploy(Path(path), ServeConfig(port=_free_port()), replicas=1, threads=1)
        info = httpx.get(url + "/v1/map", timeout=60).json()
        for name_, data, intr in uploads[:3]:  # intrinsics of the room: the replica's peak is the map's
            httpx.post(url + "/v1/localize", files={"image": (name_, data, "image/png")},
                       data={"intrinsics": intr}, timeout=300)
        out[name] = {"num_gaussians": info["num_gaussians"], "replica_rss_mb": [_rss_mb(p) for p in _replica_pids()]}
        print(name, out[name], flush=True)
        shutdown()
    ray.shutdown()
    return out


def main(argv=None) -> int:
    args = _parse(argv)
    if args.single_threads is not None:
        print(json.dumps(_single_worker(args)))
        return 0
    block = {"single": part_single, "batch": part_batch, "serve": part_serve, "memory": part_memory}[args.part](args)
    results = json.loads(args.out.read_text()) if args.out.is_file() else {}
    results[args.part] = block
    results["machine"] = {"cpus": os.cpu_count(), "usable_cpus": len(os.sched_getaffinity(0))}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    tmp.replace(args.out)
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
