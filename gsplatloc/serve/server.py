"""Running the app with uvicorn: :func:`run_server` (blocking; ``gsplatloc serve``) and
:class:`ServerThread` (in a background thread on a free loopback port; tests, notebooks)."""
from __future__ import annotations

import logging
import socket
import sys
import threading
import time
from typing import Optional

from ..errors import GsplatlocError
from .config import ServeConfig

log = logging.getLogger("gsplatloc.serve")


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise GsplatlocError(f"cannot listen on {host}:{port} ({e.strerror or e})") from None
    sock.set_inheritable(True)
    return sock


def _uvicorn_config(app, config: ServeConfig, log_level: str):
    import uvicorn

    return uvicorn.Config(app, log_level=log_level, access_log=False, lifespan="on",
                          # connections beyond this get uvicorn's own 503 (memory stays bounded:
                          # every open upload is buffered up to --max-image-mb)
                          limit_concurrency=max(32, 4 * config.max_queue), timeout_graceful_shutdown=5,
                          log_config=None)


def setup_logging(level: int = logging.INFO) -> Optional[logging.Handler]:
    """One line per record on stderr (the request records are JSON already); returns the
    handler added (None when the logger has one already)."""
    lg = logging.getLogger("gsplatloc.serve")
    if lg.handlers:
        return None
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter("%(message)s"))
    lg.addHandler(h)
    lg.setLevel(level)
    return h


def _remove_handler(h: Optional[logging.Handler]) -> None:
    if h is not None:
        logging.getLogger("gsplatloc.serve").removeHandler(h)


def run_server(localizer_or_map, config: Optional[ServeConfig] = None, ready_message: bool = True) -> None:
    """Load the map (and XFeat) once, bind ``config.host:config.port`` and serve until
    Ctrl-C / SIGTERM. Bad maps and a port in use raise one-line :class:`GsplatlocError`."""
    import uvicorn

    from .app import create_app

    config = config or ServeConfig()
    sock = _bind(config.host, config.port)  # before the map loads: a port in use fails at once
    handler = setup_logging()
    try:
        app = create_app(localizer_or_map, config)
        info = app.state.map_info
        if ready_message:
            host = f"[{config.host}]" if ":" in config.host else config.host
            print(f"serving {info['name']} ({info['num_gaussians']} Gaussians, {info['units']}) on "
                  f"http://{host}:{sock.getsockname()[1]} (variant {config.variant}, device {info['device']}, "
                  f"queue {config.max_queue}); API docs at /docs", flush=True)
        try:
            uvicorn.Server(_uvicorn_config(app, config, "info")).run(sockets=[sock])
        except KeyboardInterrupt:  # uvicorn re-raises the Ctrl-C it handled, after a graceful shutdown
            pass
    finally:
        sock.close()
        _remove_handler(handler)


class ServerThread:
    """uvicorn serving ``app`` in a daemon thread on ``host:port`` (0: a free port).

        with ServerThread(create_app(loc, cfg)) as srv:
            httpx.get(srv.url + "/v1/health")
    """

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0, log_level: str = "warning",
                 start_timeout: float = 120.0):
        import uvicorn

        self.app, self.host = app, host
        self._sock = _bind(host, port)
        self.port = self._sock.getsockname()[1]
        cfg = getattr(app.state, "config", None) or ServeConfig()
        self.server = uvicorn.Server(_uvicorn_config(app, cfg, log_level))
        self.server.install_signal_handlers = lambda: None  # older uvicorn; newer skips off the main thread
        self._thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self._sock]},
                                        name="gsplatloc-uvicorn", daemon=True)
        self.start_timeout = start_timeout

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def start(self) -> "ServerThread":
        self._thread.start()
        t_end = time.monotonic() + self.start_timeout
        while not self.server.started:
            if not self._thread.is_alive():
                raise GsplatlocError("the server stopped during start-up (see the log)")
            if time.monotonic() > t_end:
                raise GsplatlocError(f"the server did not start in {self.start_timeout:g} s")
            time.sleep(0.02)
        return self

    def stop(self, timeout: float = 15.0) -> None:
        self.server.should_exit = True
        self._thread.join(timeout)
        self._sock.close()

    def __enter__(self) -> "ServerThread":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
