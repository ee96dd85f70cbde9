"""Prometheus metrics of one app (its own registry, so several apps can live in one process)."""
from __future__ import annotations

from typing import Callable

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

STAGE_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
REQUEST_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0, 30.0, 60.0)
_OUTCOMES = {400: "bad_request", 413: "too_large", 415: "bad_request", 503: "queue_full", 504: "timeout"}


def outcome_label(status: int) -> str:
    """The ``outcome`` label of an error answer with HTTP ``status``."""
    return _OUTCOMES.get(status, "error" if status >= 500 else "bad_request")


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self, queue_depth: Callable[[], float], sessions: Callable[[], float], busy: Callable[[], float]):
        r = self.registry = CollectorRegistry()
        self.requests = Counter("gsplatloc_requests", "HTTP requests by endpoint and outcome",
                                ["endpoint", "outcome"], registry=r)
        self.latency = Histogram("gsplatloc_request_seconds", "Time from request to response of POST /v1/localize "
                                 "by outcome", ["outcome"], buckets=REQUEST_BUCKETS, registry=r)
        self.stages = Histogram("gsplatloc_stage_seconds", "Time per stage of localized requests (decode, queue, "
                                "features, matching, pnp, render, refine, verify, tracking, total)", ["stage"],
                                buckets=STAGE_BUCKETS, registry=r)
        self.frames = Counter("gsplatloc_session_frames", "Session frames by mode (tracked, relocalized, prior)",
                              ["mode"], registry=r)
        Gauge("gsplatloc_queue_depth", "Requests waiting for the localizer worker", registry=r).set_function(queue_depth)
        Gauge("gsplatloc_worker_busy", "1 while the worker localizes a request", registry=r).set_function(busy)
        Gauge("gsplatloc_sessions_active", "Sessions alive (not expired)", registry=r).set_function(sessions)

    def render(self) -> bytes:
        return generate_latest(self.registry)
