"""A Python client of the localization service (``gsplatloc serve``; docs/service.md).

    from gsplatloc.client import Client
    with Client("http://127.0.0.1:8000") as c:
        c.health()                                   # {"status": "ok"}
        c.map_info()                                 # GET /v1/map
        r = c.localize("query.jpg", K)               # K [3,3], (fx, fy, cx, cy) or "fx,fy,cx,cy"
        if r["localized"]:
            R, t = Client.pose(r)                    # world-to-camera
        r = c.localize(frame_rgb, K, session="cam-1")  # tracking: r["session"]["mode"]

Images are paths (sent as they are), encoded bytes, or RGB uint8 arrays [H,W,3] (sent
as PNG). Errors (4xx/5xx) raise :class:`ServiceError` with ``status``, the server's
one-line message and ``retry_after`` (seconds, for 503). Needs ``httpx``
(``pip install 'gsplatloc[serve]'``).
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from .errors import GsplatlocError

__all__ = ["Client", "ServiceError"]


class ServiceError(GsplatlocError):
    """A 4xx/5xx answer: ``status``, ``message`` (the server's ``error``), ``retry_after``."""

    def __init__(self, status: int, message: str, retry_after: Optional[float] = None,
                 request_id: Optional[str] = None):
        super().__init__(f"HTTP {status}: {message}")
        self.status, self.message, self.retry_after, self.request_id = status, message, retry_after, request_id


def _intrinsics_text(K) -> str:
    if isinstance(K, str):
        return K
    a = np.asarray(K, dtype=np.float64)
    if a.shape == (3, 3):
        a = np.array([a[0, 0], a[1, 1], a[0, 2], a[1, 2]])
    if a.shape != (4,):
        raise GsplatlocError(f"intrinsics must be K [3,3], (fx, fy, cx, cy) or 'fx,fy,cx,cy', got shape {a.shape}")
    return ",".join(f"{v:.12g}" for v in a)


def _image_part(image) -> tuple[str, bytes, str]:
    if isinstance(image, (str, Path)):
        p = Path(image)
        if not p.is_file():
            raise GsplatlocError(f"{p}: image not found")
        mime = "image/png" if p.suffix.lower() == ".png" else "image/jpeg"
        return p.name, p.read_bytes(), mime
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        return ("image.png" if data[:4] == b"\x89PNG" else "image.jpg"), data, \
            ("image/png" if data[:4] == b"\x89PNG" else "image/jpeg")
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise GsplatlocError(f"image arrays must be RGB uint8 [H,W,3], got {a.dtype} {a.shape}")
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "PNG", compress_level=1)
    return "image.png", buf.getvalue(), "image/png"


class Client:
    """HTTP client of one service at ``url`` (keeps its connection open; ``close()`` or
    ``with``)."""

    def __init__(self, url: str = "http://127.0.0.1:8000", timeout: float = 60.0):
        import httpx

        self.url = url.rstrip("/")
        self._http = httpx.Client(base_url=self.url, timeout=timeout)

    def _check(self, r) -> dict:
        try:
            body = r.json()
        except ValueError:
            body = {"error": r.text.strip()[:200] or r.reason_phrase}
        if r.status_code >= 400:
            ra = r.headers.get("retry-after")
            raise ServiceError(r.status_code, str(body.get("error", body)), float(ra) if ra else None,
                               r.headers.get("x-request-id"))
        return body

    def health(self) -> dict:
        return self._check(self._http.get("/v1/health"))

    def map_info(self) -> dict:
        return self._check(self._http.get("/v1/map"))

    def localize(self, image: Union[str, Path, bytes, np.ndarray], K: Union[np.ndarray, Sequence[float], str],
                 variant: Optional[str] = None, prior: Optional[tuple] = None, session: Optional[str] = None,
                 request_id: Optional[str] = None) -> dict:
        """POST /v1/localize; the response JSON (docs/service.md). ``prior``: (R [3,3], t [3])
        world-to-camera, or (qvec [4], tvec [3])."""
        data = {"intrinsics": _intrinsics_text(K)}
        if variant is not None:
            data["variant"] = variant
        if session is not None:
            data["session"] = session
        if prior is not None:
            from .geometry import rotmat_to_quat

            q, t = np.asarray(prior[0], dtype=np.float64), np.asarray(prior[1], dtype=np.float64)
            if q.shape == (3, 3):
                q = rotmat_to_quat(q)
            data["qvec"] = ",".join(f"{v:.17g}" for v in q.reshape(-1))
            data["tvec"] = ",".join(f"{v:.17g}" for v in t.reshape(-1))
        headers = {"X-Request-ID": request_id} if request_id else {}
        if session is not None:  # Ray Serve routes a session's frames to one replica by this header
            headers["serve_multiplexed_model_id"] = session
        return self._check(self._http.post("/v1/localize", files={"image": _image_part(image)}, data=data,
                                           headers=headers))

    @staticmethod
    def pose(response: dict) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """(R [3,3], t [3]) world-to-camera of a localize response, or None."""
        if not response.get("localized"):
            return None
        from .geometry import quat_to_rotmat

        return quat_to_rotmat(np.array(response["qvec"])), np.array(response["tvec"], dtype=np.float64)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
