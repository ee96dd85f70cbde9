"""Settings of the service (``gsplatloc serve`` options; docs/service.md)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

from ..util.config import ConfigError, check_config


@dataclass
class ServeConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    variant: Literal["coarse", "base", "fine"] = "base"  # when a request gives none
    device: str = "auto"
    max_queue: int = 8  # requests waiting for the worker (the one running not counted); more: 503
    max_image_mb: float = 20.0  # larger uploads: 413 (the request body may hold 1 MiB more for the fields)
    max_image_pixels: int = 100_000_000  # larger images (from the header, before decoding): 413
    request_timeout_s: float = 30.0  # queue wait + localization; over it: 504 (the work is dropped or discarded)
    retry_after_s: Optional[int] = None  # Retry-After of a 503; None: estimated from the queue and service time
    session_ttl_s: float = 60.0  # a session not seen for this long is forgotten
    max_sessions: int = 1000  # the least recently seen session is dropped beyond this
    min_confidence: Optional[float] = None  # answers (and sessions' tracked poses) need this confidence at least (None: the localizer's)
    torch_threads: Optional[int] = None  # torch.set_num_threads in the worker; None: the CPUs this process may use (affinity, cgroup quota); 0: leave as is
    warmup: bool = True  # one tiny localization at start-up (compiles / loads kernels before the first request)
    map_name: Optional[str] = None  # the name responses report; None: the map folder's name, else map.json's scene

    def __post_init__(self) -> None:
        check_config(self, integers=("port", "max_queue", "max_image_pixels", "retry_after_s", "max_sessions",
                                     "torch_threads"),
                     positive=("max_queue", "max_image_mb", "max_image_pixels", "request_timeout_s", "retry_after_s",
                               "session_ttl_s", "max_sessions"),
                     nonnegative=("port", "torch_threads"))
        if self.min_confidence is not None and not 0.0 <= float(self.min_confidence) <= 1.0:
            raise ConfigError(f"ServeConfig.min_confidence = {self.min_confidence!r}: must be in [0, 1] or None")

    @property
    def max_body_bytes(self) -> int:
        """Largest accepted request body: the image limit plus 1 MiB for the other fields."""
        return int(self.max_image_mb * 1024 * 1024) + (1 << 20)
