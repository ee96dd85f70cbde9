"""Sessions: tracking a moving camera frame by frame (docs/service.md, "Tracking").

A request with a ``session`` id is one frame of that session's camera:

* the session's last two poses give a **constant-velocity prediction** (per frame, not
  per second: ``T_pred = (T_1 T_0^-1) T_1`` for world-to-camera 4x4 poses ``T_0, T_1``;
  one pose: that pose), the **prior**;
* **Base** refines the prior (no keypoints, no Coarse: the warp only), and the result's
  confidence (gsplatloc.localize.confidence: photometric signals without Coarse's matches)
  decides: confidence >= the threshold (the larger of the localizer's ``min_confidence``
  and the session's reference confidence - ``TRACK_CONFIDENCE_DROP``) -> ``mode = "tracked"``;
* below it the track is lost and the frame is **relocalized** from scratch (Coarse + the
  request's variant); the velocity history restarts from that pose, unless the new pose
  is within one frame's plausible motion of the last one (``MAX_STEP_*``: the refinement
  failed but the camera did not jump). A frame that is not localized either way clears
  the session's poses (the next frame relocalizes).

An explicit prior in the request (qvec/tvec) replaces the prediction (``mode = "prior"``,
refined by the request's variant as :meth:`Localizer.localize` does, not verified).
Sessions not seen for ``ttl_s`` are forgotten; beyond ``max_sessions`` the least recently
seen one is dropped.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

#: a relocalized pose at most this far (x the map's extent) and this many degrees from the
#: last pose keeps the velocity history (the track was lost, the camera did not jump)
MAX_STEP_EXTENT, MAX_STEP_DEG = 0.1, 10.0
#: a tracked pose must also score at least the session's reference confidence (the best
#: since its last relocalization) minus this: a drifting pose can still pass the fixed threshold
TRACK_CONFIDENCE_DROP = 0.15


@dataclass
class Session:
    id: str
    created: float
    last_seen: float
    frames: int = 0
    tracked: int = 0
    relocalized: int = 0
    poses: list = field(default_factory=list)  # the last two localized (R, t), oldest first
    ref_confidence: Optional[float] = None  # best confidence since the last relocalization

    def predict(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """Constant-velocity prediction of the next pose, or None without a pose."""
        if not self.poses:
            return None
        R1, t1 = self.poses[-1]
        if len(self.poses) < 2:
            return R1.copy(), t1.copy()
        R0, t0 = self.poses[-2]
        dR = R1 @ R0.T  # T_1 T_0^-1
        dt = t1 - dR @ t0
        R = _orthonormal(dR @ R1)
        return R, dR @ t1 + dt

    def push(self, R: np.ndarray, t: np.ndarray, restart: bool = False) -> None:
        pose = (np.array(R, dtype=np.float64), np.array(t, dtype=np.float64))
        self.poses = [pose] if restart else (self.poses + [pose])[-2:]

    def state(self, mode: str, new: bool, **extra) -> dict:
        return {"id": self.id, "mode": mode, "new": new, "frame": self.frames, "tracked_frames": self.tracked,
                "relocalized_frames": self.relocalized, **extra}


def _orthonormal(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


class SessionStore:
    """Sessions by id with a time-to-live and a bound on their number (thread-safe)."""

    def __init__(self, ttl_s: float, max_sessions: int, clock: Callable[[], float] = time.monotonic):
        self.ttl_s, self.max_sessions, self.clock = float(ttl_s), int(max_sessions), clock
        self._sessions: "OrderedDict[str, Session]" = OrderedDict()
        self._lock = threading.Lock()
        self.expired = 0  # sessions forgotten after the TTL, since start
        self.evicted = 0  # sessions dropped for the bound, since start

    def _purge(self, now: float) -> None:
        while self._sessions:
            sid, s = next(iter(self._sessions.items()))  # least recently seen first
            if now - s.last_seen <= self.ttl_s:
                break
            del self._sessions[sid]
            self.expired += 1

    def get(self, sid: str) -> tuple[Session, bool]:
        """(session, new): the live session ``sid``, or a new one (also when it expired)."""
        with self._lock:
            now = self.clock()
            self._purge(now)
            s = self._sessions.get(sid)
            new = s is None
            if new:
                s = Session(sid, now, now)
                self._sessions[sid] = s
                while len(self._sessions) > self.max_sessions:
                    self._sessions.popitem(last=False)
                    self.evicted += 1
            else:
                self._sessions.move_to_end(sid)
            s.last_seen = now
            return s, new

    def touch(self, s: Session) -> None:
        with self._lock:
            s.last_seen = self.clock()

    def __len__(self) -> int:
        with self._lock:
            self._purge(self.clock())
            return len(self._sessions)


def track_threshold(localizer) -> float:
    """The confidence a tracked pose needs at least: the localizer's ``min_confidence``."""
    return float(getattr(getattr(localizer, "config", None), "min_confidence", 0.0))


def localize_frame(localizer, image: np.ndarray, K: np.ndarray, variant: str, prior=None,
                   session: Optional[Session] = None, new_session: bool = False, name: str = "query"):
    """Localize one frame, tracking when ``session`` has a pose (see the module docstring).

    Returns (LocalizationResult, timing extras {stage: s}, session state dict or None).
    The session is updated in place; call from the one thread that owns ``localizer``.
    """
    extra: dict = {}
    if session is None:
        return localizer.localize(image, K, variant=variant, prior=prior, name=name), extra, None
    session.frames += 1
    if prior is not None:
        res = localizer.localize(image, K, variant=variant, prior=prior, name=name)
        _update(session, res, restart=False)
        return res, extra, session.state("prior", new_session)
    pred = session.predict()
    relocalize_reason = "new session" if new_session else "no previous pose"
    track_info: dict = {}
    if pred is not None:
        t0 = time.perf_counter()
        res = localizer.localize(image, K, variant="base", prior=pred, name=name)
        thr = track_threshold(localizer)
        if session.ref_confidence is not None:
            thr = max(thr, session.ref_confidence - TRACK_CONFIDENCE_DROP)
        conf = float(res.confidence)
        track_info = {"track_confidence": round(conf, 4), "track_threshold": round(thr, 4)}
        if res.localized and conf >= thr:
            session.tracked += 1
            session.ref_confidence = max(session.ref_confidence or conf, conf)
            _update(session, res, restart=False)
            return res, extra, session.state("tracked", new_session, **track_info)
        extra = {"tracking": time.perf_counter() - t0}  # the failed attempt, before relocalizing
        relocalize_reason = (f"tracking failed: confidence {conf:.2f} < {thr:.2f}" if res.localized or conf > 0
                             else f"tracking failed ({res.reason})")
    res = localizer.localize(image, K, variant=variant, name=name)
    session.relocalized += 1
    # the velocity survives a lost track when the new pose is one frame's motion from the
    # last one (the refinement failed, the camera did not jump); otherwise it restarts
    keep = bool(session.poses) and res.localized and _plausible_step(session.poses[-1], (res.R, res.t),
                                                                       getattr(localizer, "extent", None))
    _update(session, res, restart=not keep)
    session.ref_confidence = float(res.confidence) if res.localized else None
    return res, extra, session.state("relocalized", new_session, relocalize_reason=relocalize_reason, **track_info)


def _plausible_step(a, b, extent) -> bool:
    """Pose b is within one frame's plausible motion of pose a (MAX_STEP_*)."""
    from ..geometry import camera_center, rotation_angle_deg

    if not extent:
        return False
    dt = float(np.linalg.norm(camera_center(*a) - camera_center(*b)))
    return dt <= MAX_STEP_EXTENT * float(extent) and rotation_angle_deg(a[0], b[0]) <= MAX_STEP_DEG


def _update(session: Session, res, restart: bool) -> None:
    if res.localized:
        session.push(res.R, res.t, restart=restart)
    else:
        session.poses = []
