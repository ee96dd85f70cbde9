"""The FastAPI app: ``create_app(localizer_or_map, config)`` (docs/service.md).

:class:`_Service` holds one app's state (worker, queue, sessions, metrics) and the steps
of a request; the routes are thin functions over it, added by ``_add_*_routes``.
"""
from __future__ import annotations

import asyncio
import copy
import dataclasses
import hashlib
import json
import logging
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Callable, Optional, Union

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
from .metrics import Metrics, outcome_label
from .middleware import LOCALIZE_PATH, BodyLimit, request_id_from_scope
from .tracking import SessionStore
from .worker import Job, JobResult, LocalizerWorker, QueueFull

log = logging.getLogger("gsplatloc.serve")
DECODE_SLOTS = 2  # decoded uploads in memory at once (before the queue)


# ---------------------------------------------------------------------- response models (OpenAPI docs)
class LocalizeResponse(BaseModel):
    id: str = Field(description="the request's id (X-Request-ID when the client sent one)")
    localized: bool
    qvec: Optional[list[float]] = Field(None, description="world-to-camera rotation (w, x, y, z), w >= 0")
    tvec: Optional[list[float]] = Field(None, description="world-to-camera translation: x_cam = R X + t")
    center: Optional[list[float]] = Field(None, description="camera centre C = -R^T t, scene units")
    num_inliers: int
    confidence: float = Field(description="probability in [0, 1] that the pose is right (0 when none was solved)")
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
    """(localizer, map folder or None), with ``config.min_confidence`` applied (to a copy of
    a given localizer: its other users keep theirs)."""
    loc, path = _load_localizer(localizer_or_map, config)
    if config.min_confidence is not None and loc.config.min_confidence != config.min_confidence:
        loc = copy.copy(loc)
        loc.config = dataclasses.replace(loc.config, min_confidence=float(config.min_confidence))
    return loc, path


def _load_localizer(localizer_or_map, config: ServeConfig):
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
    summary = {k: tr[k] for k in ("iterations", "render_side", "feature_side", "max_side", "feature_max_side",
                                  "num_mapping_frames", "extent",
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


@dataclass
class _LocalizeForm:
    """The text fields of ``POST /v1/localize``, as sent."""

    intrinsics: str
    variant: Optional[str]
    qvec: Optional[str]
    tvec: Optional[str]
    session: Optional[str]


class _Refused(Exception):
    """An accepted request answered with an error: ``status`` (500, 503, 504), one-line
    ``message`` and extra ``headers``."""

    def __init__(self, status: int, message: str, headers: Optional[dict] = None):
        super().__init__(message)
        self.status, self.message, self.headers = status, message, headers


class _Service:
    """One app's state and the steps of a request that its routes share."""

    def __init__(self, loc, path: Optional[Path], config: ServeConfig, clock: Callable[[], float] = time.monotonic):
        self.loc, self.config = loc, config
        self.info = map_info(loc, path, config)
        self.sessions = SessionStore(config.session_ttl_s, config.max_sessions, clock=clock)
        self.worker = LocalizerWorker(loc, config.max_queue, self.sessions, config.torch_threads,
                                      config.warmup)
        self.metrics = Metrics(lambda: self.worker.depth, lambda: len(self.sessions),
                               lambda: 1.0 if self.worker.busy else 0.0)
        self.max_side = getattr(getattr(loc, "config", None), "max_side", None)
        self.decode_limit = anyio.CapacityLimiter(DECODE_SLOTS)

    def log_request(self, record: dict) -> None:
        log.info(json.dumps(record, separators=(",", ":"), default=str))

    def on_reject(self, status: int, message: str, rid: str) -> None:
        """Count and log a request the body limit refused."""
        outcome = outcome_label(status)
        self.metrics.requests.labels(LOCALIZE_PATH, outcome).inc()
        self.log_request({"event": "localize", "id": rid, "status": status, "outcome": outcome, "error": message})

    def error(self, status: int, message: str, rid: Optional[str], t0: Optional[float] = None, headers=None,
              session: Optional[str] = None) -> JSONResponse:
        """The one-line error answer of ``POST /v1/localize``, counted and logged."""
        message = " ".join(str(message).split())
        outcome = outcome_label(status)
        self.metrics.requests.labels(LOCALIZE_PATH, outcome).inc()
        rec = {"event": "localize", "id": rid, "session": session, "status": status, "outcome": outcome,
               "error": message}
        if t0 is not None:
            dt = time.perf_counter() - t0
            self.metrics.latency.labels(outcome).observe(dt)
            rec["time_s"] = round(dt, 4)
        self.log_request(rec)
        h = {"X-Request-ID": rid} if rid else {}
        h.update(headers or {})
        return JSONResponse({"error": message, "id": rid}, status_code=status, headers=h)

    def decode(self, data: bytes, name: str, K: np.ndarray):
        """(image, K) prepared as the localizer's first step (resized to its feature
        resolution: smaller jobs in the queue), and the upload's (width, height)."""
        from ..localize.localizer import Localizer

        img = decode_upload(data, name, self.config.max_image_pixels)
        H, W = img.shape[:2]
        check_principal_point(K, W, H)
        try:
            img2, K2, _ = Localizer._prepare(img, K, self.max_side)
        except GsplatlocError as e:
            raise BadRequest(str(e)) from None
        return img2, K2, (W, H)

    async def localize(self, request: Request, image: UploadFile, form: _LocalizeForm) -> JSONResponse:
        """``POST /v1/localize``: the checks in contract order (each a one-line 4xx), the
        queued localization, the answer."""
        t0 = time.perf_counter()
        rid = request_id_from_scope(request.scope)
        sid = None
        try:
            if "request_id_error" in request.scope["state"]:
                raise BadRequest(request.scope["state"]["request_id_error"])
            sid = parse_id(form.session, "session")
            job, size, t_decode = await self._job(rid, sid, image, form, t0)
            out = await self._run(job, t0)
        except _Refused as e:
            return self.error(e.status, e.message, rid, t0, e.headers, sid)
        except BadRequest as e:
            return self.error(e.status, e.message, rid, t0, session=sid)
        assert out.id == rid, (out.id, rid)  # a job's result goes to its own request only
        return self._answer(job, out, size, t_decode, t0)

    async def _job(self, rid: str, sid: Optional[str], image: UploadFile, form: _LocalizeForm, t0: float):
        """(the queued Job, the upload's (width, height), seconds to decode); BadRequest
        for the first field or image the contract refuses."""
        config = self.config
        data = await image.read()
        limit = int(config.max_image_mb * (1 << 20))
        if len(data) > limit:
            raise BadRequest(f"image of {len(data) / (1 << 20):.1f} MB is larger than {config.max_image_mb:g} MB "
                             "(--max-image-mb)", 413)
        v = parse_variant(form.variant, config.variant)
        K = parse_intrinsics(form.intrinsics)
        prior = parse_prior(form.qvec, form.tvec)
        name = image.filename or "image"
        async with self.decode_limit:
            img, K2, size = await anyio.to_thread.run_sync(self.decode, data, name, K)
        t_decode = time.perf_counter() - t0
        return Job(rid, img, K2, v, prior, sid), size, t_decode

    async def _run(self, job: Job, t0: float) -> JobResult:
        """The job through the worker's queue; _Refused when the queue is full (503), the
        request times out (504) or fails (500); BadRequest for a GsplatlocError."""
        config = self.config
        try:
            fut = self.worker.submit(job)
        except QueueFull:
            ra = config.retry_after_s or self.worker.retry_after()
            raise _Refused(503, f"server busy: {config.max_queue} requests are waiting (--max-queue); retry "
                                f"after {ra} s", {"Retry-After": str(ra)}) from None
        remaining = config.request_timeout_s - (time.perf_counter() - t0)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(fut), timeout=max(remaining, 0.001))
        except (asyncio.TimeoutError, TimeoutError):
            raise _Refused(504, f"timed out after {config.request_timeout_s:g} s (queue wait + localization; "
                                "the request was dropped)") from None
        except asyncio.CancelledError:
            fut.cancel()
            raise
        except GsplatlocError as e:
            raise BadRequest(str(e)) from None
        except Exception as e:  # noqa: BLE001 -- one request fails, the server keeps serving
            log.exception("request %s failed", job.id)
            raise _Refused(500, f"internal error: {type(e).__name__}: {e}") from None

    def _answer(self, job: Job, out: JobResult, size: tuple[int, int], t_decode: float, t0: float) -> JSONResponse:
        """The 200 answer of a localized (or not localized) image, counted and logged."""
        res = out.result
        timing = {k: float(x) for k, x in res.timing.items()}
        timing.update({k: float(x) for k, x in out.extra_timing.items()})
        timing["decode"], timing["queue"] = t_decode, float(out.queue_s)
        timing["server"] = time.perf_counter() - t0
        body = {
            "id": job.id,
            "localized": bool(res.localized),
            "qvec": finite_list(res.qvec) if res.localized else None,
            "tvec": finite_list(res.t) if res.localized else None,
            "center": finite_list(res.center) if res.localized else None,
            "num_inliers": int(res.num_inliers),
            "confidence": float(res.confidence),
            "timing_s": {k: round(x, 6) for k, x in timing.items()},
            "reason": None if res.localized else (res.reason or "not localized"),
            "map": self.info["name"],
            "variant": job.variant,
            "image_size": [int(size[0]), int(size[1])],
            "session": out.session,
        }
        self._count_answer(job, out, body, timing)
        return JSONResponse(body, headers={"X-Request-ID": job.id})

    def _count_answer(self, job: Job, out: JobResult, body: dict, timing: dict) -> None:
        """Metrics and the log line of a 200 answer ``body``."""
        metrics = self.metrics
        outcome = "localized" if body["localized"] else "not_localized"
        metrics.requests.labels(LOCALIZE_PATH, outcome).inc()
        metrics.latency.labels(outcome).observe(timing["server"])
        for k, x in timing.items():
            if k != "server":
                metrics.stages.labels(k).observe(x)
        if out.session is not None:
            metrics.frames.labels(out.session["mode"]).inc()
        self.log_request({"event": "localize", "id": job.id, "session": job.session, "status": 200,
                          "outcome": outcome, "mode": None if out.session is None else out.session["mode"],
                          "variant": job.variant, "num_inliers": body["num_inliers"], "reason": body["reason"],
                          "timing_s": body["timing_s"]})


# ---------------------------------------------------------------------- the app
def create_app(localizer_or_map: Union[object, str, Path], config: Optional[ServeConfig] = None,
               clock: Callable[[], float] = time.monotonic) -> FastAPI:
    """The ASGI app over one localizer. ``localizer_or_map``: a :class:`Localizer`, a
    :class:`GaussianMap` or a map folder (loaded now, with XFeat). The worker thread starts
    with the app (lifespan) and stops with it; run it with uvicorn (:func:`run_server`,
    :class:`ServerThread`). ``clock``: seconds, what session lifetimes (``session_ttl_s``)
    are measured on."""
    config = config or ServeConfig()
    loc, path = _load(localizer_or_map, config)
    svc = _Service(loc, path, config, clock)
    app = FastAPI(title="gsplatloc", summary="Visual localization against a 3D Gaussian Splatting map",
                  description="POST an image and its intrinsics to /v1/localize; see docs/service.md.",
                  version=_version(), lifespan=_lifespan(svc))
    app.state.worker, app.state.sessions, app.state.metrics, app.state.config = (svc.worker, svc.sessions,
                                                                                 svc.metrics, config)
    app.state.localizer, app.state.map_info = loc, svc.info
    app.add_middleware(BodyLimit, max_bytes=config.max_body_bytes, on_reject=svc.on_reject)
    _add_error_handlers(app, svc)
    _add_info_routes(app, svc)
    _add_localize_route(app, svc)
    return app


def _lifespan(svc: _Service):
    """The app's lifespan: the worker starts (and warms up) with it and stops with it."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        worker, info, config = svc.worker, svc.info, svc.config
        worker.start()
        await anyio.to_thread.run_sync(worker.wait_ready)
        if worker.startup_error is not None:
            raise worker.startup_error
        log.info(json.dumps({"event": "start", "map": info["name"], "num_gaussians": info["num_gaussians"],
                             "device": info["device"], "variant": config.variant, "max_queue": config.max_queue}))
        yield
        await anyio.to_thread.run_sync(worker.stop)

    return lifespan


def _add_error_handlers(app: FastAPI, svc: _Service) -> None:
    """Validation and HTTP errors as one-line JSON (``POST /v1/localize``'s counted and logged)."""

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        rid = request_id_from_scope(request.scope)
        first = (exc.errors() or [{}])[0]
        loc_ = [str(x) for x in first.get("loc", ()) if x not in ("body", "query", "header")]
        field = loc_[0] if loc_ else "request"
        if first.get("type") == "missing":
            msg = f"missing form field {field!r} (multipart/form-data with image and intrinsics expected)"
        else:
            msg = f"{field}: {first.get('msg', 'invalid value')}"
        if request.url.path == LOCALIZE_PATH:
            return svc.error(400, msg, rid)
        return JSONResponse({"error": msg}, status_code=400)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        if request.url.path == LOCALIZE_PATH and 400 <= exc.status_code < 500:  # e.g. a malformed multipart body
            return svc.error(exc.status_code, str(exc.detail), request_id_from_scope(request.scope),
                             headers=exc.headers)
        return JSONResponse({"error": str(exc.detail)}, status_code=exc.status_code, headers=exc.headers)


def _add_info_routes(app: FastAPI, svc: _Service) -> None:
    """``GET /v1/health``, ``GET /v1/map`` and ``GET /metrics``."""
    metrics = svc.metrics

    @app.get("/v1/health", summary="liveness: the worker is up")
    async def health():
        metrics.requests.labels("/v1/health", "ok").inc()
        return {"status": "ok"}

    @app.get("/v1/map", summary="the map being served (from map.json)")
    async def get_map():
        metrics.requests.labels("/v1/map", "ok").inc()
        return svc.info

    @app.get("/metrics", summary="Prometheus metrics (text format)")
    async def get_metrics():
        metrics.requests.labels("/metrics", "ok").inc()
        return Response(metrics.render(), media_type=metrics.content_type)


def _add_localize_route(app: FastAPI, svc: _Service) -> None:
    """``POST /v1/localize``: its form fields (the OpenAPI contract) over :meth:`_Service.localize`."""

    @app.post(LOCALIZE_PATH, summary="localize one image", response_model=LocalizeResponse,
              responses={status: {"model": ErrorResponse} for status in (400, 413, 415, 500, 503, 504)})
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
        """The camera pose of one image in the map; every refused input is a one-line 4xx."""
        return await svc.localize(request, image, _LocalizeForm(intrinsics, variant, qvec, tvec, session))


def _version() -> str:
    from .. import __version__

    return str(__version__)
