"""The one localizer worker: a thread that owns the :class:`Localizer` and a bounded
queue in front of it.

Requests are localized one at a time in arrival order (the CPU has no room for two;
torch's intra-op threads parallelise each request). A full queue refuses at once
(:class:`QueueFull` -> ``503``); a job whose caller gave up (timed out) before it
started is skipped. Every job carries its request's id, and its result goes to that
request's future only, so answers cannot be mixed up.
"""
from __future__ import annotations

import concurrent.futures
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..util.device import usable_cpus
from .tracking import SessionStore, localize_frame

log = logging.getLogger("gsplatloc.serve")


class QueueFull(Exception):
    """The queue holds ``max_queue`` requests already."""


@dataclass
class Job:
    id: str
    image: np.ndarray
    K: np.ndarray
    variant: str
    prior: Optional[tuple] = None
    session: Optional[str] = None
    enqueued: float = field(default_factory=time.perf_counter)
    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)


@dataclass
class JobResult:
    id: str
    result: object  # LocalizationResult
    extra_timing: dict
    session: Optional[dict]
    queue_s: float


class LocalizerWorker:
    def __init__(self, localizer, max_queue: int, sessions: SessionStore,
                 torch_threads: Optional[int] = None, warmup: bool = True):
        self.localizer = localizer
        self.sessions = sessions
        self.torch_threads = torch_threads
        self.warmup = warmup
        self._q: "queue.Queue[Optional[Job]]" = queue.Queue(maxsize=max_queue)
        self._thread = threading.Thread(target=self._loop, name="gsplatloc-localizer", daemon=True)
        self._ready = threading.Event()
        self.busy = False
        self.processed = 0
        self._service_s: Optional[float] = None  # moving average of the time per job
        self.startup_error: Optional[BaseException] = None

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        self._thread.start()

    def wait_ready(self, timeout: Optional[float] = None) -> bool:
        return self._ready.wait(timeout)

    def stop(self, timeout: float = 10.0) -> None:
        if not self._thread.is_alive():
            return
        while True:  # drop what waits, then the sentinel
            try:
                job = self._q.get_nowait()
            except queue.Empty:
                break
            if job is not None:
                job.future.cancel()
        self._q.put(None)
        self._thread.join(timeout)

    # ------------------------------------------------------------------ queue
    def submit(self, job: Job) -> concurrent.futures.Future:
        try:
            self._q.put_nowait(job)
        except queue.Full:
            raise QueueFull() from None
        return job.future

    @property
    def depth(self) -> int:
        """Requests waiting (the one being localized not counted)."""
        return self._q.qsize()

    def retry_after(self) -> int:
        """Seconds a refused client should wait: the queue's estimated drain time (>= 1)."""
        per = self._service_s if self._service_s is not None else 1.0
        return max(1, math.ceil((self.depth + 1) * per))

    # ------------------------------------------------------------------ thread
    def _loop(self) -> None:
        try:
            import torch

            n = usable_cpus() if self.torch_threads is None else self.torch_threads
            if n:
                torch.set_num_threads(n)
            if self.warmup:
                self._warmup()
        except BaseException as e:  # noqa: BLE001 -- reported by the app's start-up
            self.startup_error = e
        finally:
            self._ready.set()
        while True:
            job = self._q.get()
            if job is None:
                return
            if not job.future.set_running_or_notify_cancel():  # its request timed out while waiting
                continue
            self.busy = True
            t0 = time.perf_counter()
            try:
                sess, new = (self.sessions.get(job.session) if job.session else (None, False))
                res, extra, state = localize_frame(self.localizer, job.image, job.K, job.variant, job.prior,
                                                   sess, new, name=job.id)
                if sess is not None:
                    self.sessions.touch(sess)
                job.future.set_result(JobResult(job.id, res, extra, state, t0 - job.enqueued))
            except BaseException as e:  # noqa: BLE001 -- goes to the request, the worker keeps serving
                job.future.set_exception(e)
            finally:
                dt = time.perf_counter() - t0
                self._service_s = dt if self._service_s is None else 0.8 * self._service_s + 0.2 * dt
                self.processed += 1
                self.busy = False

    def _warmup(self) -> None:
        """One tiny localization (XFeat, a render, the warp) so the first request does not
        pay for lazy initialisation (the compiled render backend, allocator pools)."""
        t0 = time.perf_counter()
        rng = np.random.default_rng(0)
        img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
        try:
            self.localizer.localize(img, K, variant="coarse")
            self.localizer.localize(img, K, variant="base", prior=(np.eye(3), np.zeros(3)))
        except Exception as e:  # noqa: BLE001 -- a warm-up problem is not fatal
            log.warning("warm-up localization failed: %s", e)
        log.info("warm-up done in %.2f s", time.perf_counter() - t0)
