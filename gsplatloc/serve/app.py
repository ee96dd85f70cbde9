"""The FastAPI app: ``create_app(localizer_or_map, config)`` (docs/service.md)."""
from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import time
import uuid
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Optional, Union

import anyio
import numpy as np
from fastapi import FastAPI, File, Form, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..errors import GsplatlocError
from .config import ServeConfig
from .inputs import BadRequest, check_principal_point, decode_upload, finite_list, parse_id, parse_intrinsics, \
    parse_prior, parse_variant
from .metrics import Metrics
from .tracking import SessionStore
from .worker import Job, LocalizerWorker, QueueFull

log = logging.getLogger("gsplatloc.serve")
LOCALIZE_PATH = "/v1/localize"


# ---------------------------------------------------------------------- response models (OpenAPI docs)
class LocalizeResponse(BaseModel):
    id: str = Field(description="the request's id (X-Request-ID when the client sent one)")
    localized: bool
    qvec: Optional[list[float]] = Field(None, description="world-to-camera rotation (w, x, y, z), w >= 0")
    tvec: Optional[list[float]] = Field(None, description="world-to-camera translation: x_cam = R X + t")
    center: Optional[list[float]] = Field(None, description="camera centre C = -R^T t, scene units")
    num_inliers: int
    timing_s: dict[str, float]
    reason: Optional[str] = Field(None, description="why the image was not localized")
    map: str
    variant: str
    image_size: list[int] = Field(description="[width, height] of the upright image")
    session: Optional[dict] = Field(None, description="tracking state when a session id was given")


class ErrorResponse(BaseModel):
    error: str
    id: Optional[str] = None


# ---------------------------------------------------------------------- set-up
def _load(localizer_or_map, config: ServeConfig):
    from ..localize import Localizer
    from ..mapping import GaussianMap
    from ..util import resolve_device

    if isinstance(localizer_or_map, (str, Path)):
        path = Path(localizer_or_map)
        dev = resolve_device(config.device)
        return Localizer(GaussianMap.load(path, device=dev), device=dev), path
    if isinstance(localizer_or_map, GaussianMap):
        return Localizer(localizer_or_map, device=config.device), None
    if hasattr(localizer_or_map, "localize") and hasattr(localizer_or_map, "map"):
        return localizer_or_map, None
    raise GsplatlocError(f"create_app needs a Localizer, a GaussianMap or a map folder, got "
                         f"{type(localizer_or_map).__name__}")


def map_info(localizer, path: Optional[Path], config: ServeConfig) -> dict:
    """What ``GET /v1/map`` returns: map.json's identity, size, units and training summary."""
    meta = dict(getattr(localizer.map, "meta", {}) or {})
    folder = None if path is None else (path if path.is_dir() else path.parent)
    js = None if folder is None else folder / "map.json"
    raw = js.read_bytes() if js is not None and js.is_file() else json.dumps(meta, sort_keys=True, default=str).encode()
    tr = meta.get("training", {}) or {}
    summary = {k: tr[k] for k in ("iterations", "max_side", "feature_max_side", "num_mapping_frames", "extent",
                                  "depth_weight", "sh_degree", "device", "seed") if k in tr}
    for k in ("query", "train"):
        if isinstance(tr.get(k), dict):
            summary[f"{k}_views"] = tr[k]
    if isinstance(tr.get("time_s"), dict):
        summary["time_s"] = tr["time_s"]
    name = config.map_name or (folder.name if folder is not None else str(meta.get("scene") or "map"))
    return {
        "id": hashlib.sha256(raw).hexdigest()[:16],  # of map.json: changes when the map is rebuilt
        "name": name,
        "path": None if folder is None else str(folder),
        "scene": meta.get("scene"),
        "num_gaussians": int(len(localizer.map)),
        "units": meta.get("units", "unknown"),
        "descriptor": meta.get("descriptor", "xfeat"),
        "descriptor_dim": meta.get("descriptor_dim"),
        "format_version": meta.get("format_version", 1),
        "feature_resolution": meta.get("feature_resolution"),
        "training": summary,
        "device": str(getattr(localizer, "device", "cpu")),
        "default_variant": config.variant,
    }


class _BodyLimit:
    """ASGI middleware: the body of ``POST /v1/localize`` is read here, up to
    ``max_bytes``; a larger one (by Content-Length, or counted while it arrives) is
    answered ``413`` before anything parses it."""

    def __init__(self, app, max_bytes: int, on_reject):
        self.app, self.max_bytes, self.on_reject = app, int(max_bytes), on_reject

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["path"] != LOCALIZE_PATH or scope.get("method") != "POST":
            return await self.app(scope, receive, send)
        limit_mb = self.max_bytes / (1 << 20)
        cl = dict(scope.get("headers") or []).get(b"content-length")
        too_large = False
        if cl is not None:
            try:
                too_large = int(cl) > self.max_bytes
            except ValueError:
                return await self._reply(scope, receive, send, 400, "invalid Content-Length header")
        chunks, total, drained = [], 0, 0
        if not too_large:
            while True:
                msg = await receive()
                if msg["type"] == "http.disconnect":
                    return
                body = msg.get("body", b"")
                total += len(body)
                if total > self.max_bytes:
                    too_large = True
                    break
                chunks.append(body)
                if not msg.get("more_body", False):
                    break
        if too_large:
            chunks = []
            # read (and drop) what the client still sends, up to a bound, so that it sees the answer
            while drained < 4 * self.max_bytes:
                msg = await receive()
                if msg["type"] == "http.disconnect" or not msg.get("more_body", False):
                    break
                drained += len(msg.get("body", b""))
            return await self._reply(scope, receive, send, 413, f"request body larger than {limit_mb:.1f} MB "
                                                       "(the image limit, --max-image-mb, plus 1 MB for the fields)")
        body, sent = b"".join(chunks), False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)

    async def _reply(self, scope, receive, send, status: int, message: str):
        rid = _request_id_from_scope(scope)
        self.on_reject(status, message, rid)
        resp = JSONResponse({"error": message, "id": rid}, status_code=status,
                            headers={"X-Request-ID": rid, "Connection": "close"})
        await resp(scope, receive, send)


def _request_id_from_scope(scope) -> str:
    state = scope.setdefault("state", {})
    if "request_id" not in state:
        given = dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1").strip()
        try:
            state["request_id"] = parse_id(given, "X-Request-ID") or uuid.uuid4().hex[:16]
        except BadRequest:
            state["request_id"] = uuid.uuid4().hex[:16]
            state["request_id_error"] = f"invalid X-Request-ID header {given[:40]!r} (1-128 of A-Z a-z 0-9 . _ : -)"
    return state["request_id"]


def _outcome(status: int) -> str:
    return {400: "bad_request", 413: "too_large", 415: "bad_request", 503: "queue_full", 504: "timeout"}.get(
        status, "error" if status >= 500 else "bad_request")


# ---------------------------------------------------------------------- the app
def create_app(localizer_or_map: Union[object, str, Path], config: Optional[ServeConfig] = None) -> FastAPI:
    """The ASGI app over one localizer. ``localizer_or_map``: a :class:`Localizer`, a
    :class:`GaussianMap` or a map folder (loaded now, with XFeat). The worker thread starts
    with the app (lifespan) and stops with it; run it with uvicorn (:func:`run_server`,
    :class:`ServerThread`).

    Long by design: the routes are closures over one app's state (worker, queue, sessions, metrics), declared together so the contract reads in one place."""
    config = config or ServeConfig()
    loc, path = _load(localizer_or_map, config)
    info = map_info(loc, path, config)
    sessions = SessionStore(config.session_ttl_s, config.max_sessions)
    worker = LocalizerWorker(loc, config.max_queue, sessions, config.track_ncc, config.torch_threads, config.warmup)
    metrics = Metrics(lambda: worker.depth, lambda: len(sessions), lambda: 1.0 if worker.busy else 0.0)
    max_side = getattr(getattr(loc, "config", None), "max_side", None)
    decode_limit = anyio.CapacityLimiter(2)  # decoded uploads in memory at once (before the queue)

    def log_request(record: dict) -> None:
        log.info(json.dumps(record, separators=(",", ":"), default=str))

    def on_reject(status: int, message: str, rid: str) -> None:
        outcome = _outcome(status)
        metrics.requests.labels(LOCALIZE_PATH, outcome).inc()
        log_request({"event": "localize", "id": rid, "status": status, "outcome": outcome, "error": message})

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        worker.start()
        await anyio.to_thread.run_sync(worker.wait_ready)
        if worker.startup_error is not None:
            raise worker.startup_error
        log.info(json.dumps({"event": "start", "map": info["name"], "num_gaussians": info["num_gaussians"],
                             "device": info["device"], "variant": config.variant, "max_queue": config.max_queue}))
        yield
        await anyio.to_thread.run_sync(worker.stop)

    app = FastAPI(title="gsplatloc", summary="Visual localization against a 3D Gaussian Splatting map",
                  description="POST an image and its intrinsics to /v1/localize; see docs/service.md.",
                  version=_version(), lifespan=lifespan)
    app.state.worker, app.state.sessions, app.state.metrics, app.state.config = worker, sessions, metrics, config
    app.state.localizer, app.state.map_info = loc, info
    app.add_middleware(_BodyLimit, max_bytes=config.max_body_bytes, on_reject=on_reject)

    def error(status: int, message: str, rid: Optional[str], t0: Optional[float] = None, headers=None,
              session: Optional[str] = None) -> JSONResponse:
        message = " ".join(str(message).split())
        outcome = _outcome(status)
        metrics.requests.labels(LOCALIZE_PATH, outcome).inc()
        rec = {"event": "localize", "id": rid, "session": session, "status": status, "outcome": outcome,
               "error": message}
        if t0 is not None:
            dt = time.perf_counter() - t0
            metrics.latency.labels(outcome).observe(dt)
            rec["time_s"] = round(dt, 4)
        log_request(rec)
        h = {"X-Request-ID": rid} if rid else {}
        h.update(headers or {})
        return JSONResponse({"error": message, "id": rid}, status_code=status, headers=h)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        rid = _request_id_from_scope(request.scope)
        first = (exc.errors() or [{}])[0]
        loc_ = [str(x) for x in first.get("loc", ()) if x not in ("body", "query", "header")]
        field = loc_[0] if loc_ else "request"
        if first.get("type") == "missing":
            msg = f"missing form field {field!r} (multipart/form-data with image and intrinsics expected)"
        else:
            msg = f"{field}: {first.get('msg', 'invalid value')}"
        if request.url.path == LOCALIZE_PATH:
            return error(400, msg, rid)
        return JSONResponse({"error": msg}, status_code=400)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        if request.url.path == LOCALIZE_PATH and 400 <= exc.status_code < 500:  # e.g. a malformed multipart body
            return error(exc.status_code, str(exc.detail), _request_id_from_scope(request.scope), headers=exc.headers)
        return JSONResponse({"error": str(exc.detail)}, status_code=exc.status_code, headers=exc.headers)

    @app.get("/v1/health", summary="liveness: the worker is up")
    async def health():
        metrics.requests.labels("/v1/health", "ok").inc()
        return {"status": "ok"}

    @app.get("/v1/map", summary="the map being served (from map.json)")
    async def get_map():
        metrics.requests.labels("/v1/map", "ok").inc()
        return info

    @app.get("/metrics", summary="Prometheus metrics (text format)")
    async def get_metrics():
        metrics.requests.labels("/metrics", "ok").inc()
        return Response(metrics.render(), media_type=metrics.content_type)

    def decode(data: bytes, name: str, K: np.ndarray):
        from ..localize.localizer import Localizer

        img = decode_upload(data, name, config.max_image_pixels)
        H, W = img.shape[:2]
        check_principal_point(K, W, H)
        try:  # what the localizer does first (resize to its feature resolution): smaller jobs in the queue
            img2, K2, _ = Localizer._prepare(img, K, max_side)
        except GsplatlocError as e:
            raise BadRequest(str(e)) from None
        return img2, K2, (W, H)

    @app.post(LOCALIZE_PATH, summary="localize one image", response_model=LocalizeResponse,
              responses={400: {"model": ErrorResponse}, 413: {"model": ErrorResponse}, 415: {"model": ErrorResponse},
                         500: {"model": ErrorResponse}, 503: {"model": ErrorResponse},
                         504: {"model": ErrorResponse}})
    async def localize(
        request: Request,
        image: Annotated[UploadFile, File(description="JPEG or PNG (upright by its EXIF orientation)")],
        intrinsics: Annotated[str, Form(description="fx,fy,cx,cy in pixels of the (upright) image, COLMAP "
                                                    "convention")],
        variant: Annotated[Optional[str], Form(description="coarse, base or fine (default: the server's)")] = None,
        qvec: Annotated[Optional[str], Form(description="prior rotation w,x,y,z (world-to-camera)")] = None,
        tvec: Annotated[Optional[str], Form(description="prior translation x,y,z (world-to-camera)")] = None,
        session: Annotated[Optional[str], Form(description="session id: track a moving camera")] = None,
    ):
        """Long by design: the request's checks in contract order, each a one-line 4xx."""
        t0 = time.perf_counter()
        rid = _request_id_from_scope(request.scope)
        sid = None
        try:
            if "request_id_error" in request.scope["state"]:
                raise BadRequest(request.scope["state"]["request_id_error"])
            sid = parse_id(session, "session")
            data = await image.read()
            limit = int(config.max_image_mb * (1 << 20))
            if len(data) > limit:
                raise BadRequest(f"image of {len(data) / (1 << 20):.1f} MB is larger than {config.max_image_mb:g} MB "
                                 "(--max-image-mb)", 413)
            v = parse_variant(variant, config.variant)
            K = parse_intrinsics(intrinsics)
            prior = parse_prior(qvec, tvec)
            name = image.filename or "image"
            async with decode_limit:
                img, K2, (W, H) = await anyio.to_thread.run_sync(decode, data, name, K)
            t_decode = time.perf_counter() - t0
            job = Job(rid, img, K2, v, prior, sid)
            try:
                fut = worker.submit(job)
            except QueueFull:
                ra = config.retry_after_s or worker.retry_after()
                return error(503, f"server busy: {config.max_queue} requests are waiting (--max-queue); retry "
                                  f"after {ra} s", rid, t0, {"Retry-After": str(ra)}, sid)
            remaining = config.request_timeout_s - (time.perf_counter() - t0)
            try:
                out = await asyncio.wait_for(asyncio.wrap_future(fut), timeout=max(remaining, 0.001))
            except (asyncio.TimeoutError, TimeoutError):
                return error(504, f"timed out after {config.request_timeout_s:g} s (queue wait + localization; "
                                  "the request was dropped)", rid, t0, session=sid)
            except asyncio.CancelledError:
                fut.cancel()
                raise
            except GsplatlocError as e:
                raise BadRequest(str(e)) from None
            except Exception as e:  # noqa: BLE001 -- one request fails, the server keeps serving
                log.exception("request %s failed", rid)
                return error(500, f"internal error: {type(e).__name__}: {e}", rid, t0, session=sid)
        except BadRequest as e:
            return error(e.status, e.message, rid, t0, session=sid)
        assert out.id == rid, (out.id, rid)  # a job's result goes to its own request only
        res = out.result
        timing = {k: float(x) for k, x in res.timing.items()}
        timing.update({k: float(x) for k, x in out.extra_timing.items()})
        timing["decode"], timing["queue"] = t_decode, float(out.queue_s)
        timing["server"] = time.perf_counter() - t0
        body = {
            "id": rid,
            "localized": bool(res.localized),
            "qvec": finite_list(res.qvec) if res.localized else None,
            "tvec": finite_list(res.t) if res.localized else None,
            "center": finite_list(res.center) if res.localized else None,
            "num_inliers": int(res.num_inliers),
            "timing_s": {k: round(x, 6) for k, x in timing.items()},
            "reason": None if res.localized else (res.reason or "not localized"),
            "map": info["name"],
            "variant": v,
            "image_size": [int(W), int(H)],
            "session": out.session,
        }
        outcome = "localized" if res.localized else "not_localized"
        metrics.requests.labels(LOCALIZE_PATH, outcome).inc()
        metrics.latency.labels(outcome).observe(timing["server"])
        for k, x in timing.items():
            if k != "server":
                metrics.stages.labels(k).observe(x)
        if out.session is not None:
            metrics.frames.labels(out.session["mode"]).inc()
        log_request({"event": "localize", "id": rid, "session": sid, "status": 200, "outcome": outcome,
                     "mode": None if out.session is None else out.session["mode"], "variant": v,
                     "num_inliers": body["num_inliers"], "reason": body["reason"], "timing_s": body["timing_s"]})
        return JSONResponse(body, headers={"X-Request-ID": rid})

    return app


def _version() -> str:
    from .. import __version__

    return str(__version__)
