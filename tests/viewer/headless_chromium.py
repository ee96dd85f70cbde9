"""Headless Chromium driven over the DevTools protocol (websockets, a viser dependency):
open a page, wait for a condition, take screenshots, evaluate JavaScript.

The flags keep it off the network (the machine's network is closed) and use SwiftShader
(software WebGL). ``--screenshot`` with ``--virtual-time-budget`` is not used: virtual
time does not wait for viser's websocket, so its screenshots race the scene's arrival.

    python tests/viewer/headless_chromium.py URL OUT.png [--wait-text TEXT] [--fps]
"""
from __future__ import annotations

import base64
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Optional

#: executables tried on PATH, in turn
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader", "--hide-scrollbars", "--mute-audio"]


def find_chromium() -> Optional[str]:
    """The first of :data:`BROWSERS` on PATH, or None."""
    return next((p for p in map(shutil.which, BROWSERS) if p), None)


class Chromium:
    """One headless browser with one page (``with Chromium(width, height) as b:``)."""

    def __init__(self, width: int = 1280, height: int = 800, executable: Optional[str] = None,
                 timeout: float = 30.0):
        from websockets.sync.client import connect

        executable = executable or find_chromium()
        if executable is None:
            raise RuntimeError(f"no headless browser on PATH (tried {', '.join(BROWSERS)})")
        self._profile = tempfile.mkdtemp(prefix="gsplatloc-chromium-")
        self.console: list[str] = []
        self.proc = subprocess.Popen(
            [executable, *FLAGS, f"--user-data-dir={self._profile}", f"--window-size={width},{height}",
             "--remote-debugging-port=0", "--remote-allow-origins=*", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            port_file = Path(self._profile) / "DevToolsActivePort"
            t0 = time.time()
            while not port_file.is_file() or len(port_file.read_text().splitlines()) < 2:
                if self.proc.poll() is not None or time.time() - t0 > timeout:
                    raise RuntimeError(f"chromium did not start (exit status {self.proc.poll()})")
                time.sleep(0.1)
            port = int(port_file.read_text().splitlines()[0])
            import urllib.request

            t0 = time.time()
            while True:  # the page target of about:blank
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                if pages or time.time() - t0 > timeout:
                    break
                time.sleep(0.1)
            if not pages:
                raise RuntimeError("chromium has no page target")
            self._ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=timeout)
            self._id = 0
            self.send("Page.enable")
            self.send("Runtime.enable")
            self.send("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                      mobile=False)
        except BaseException:
            self.close()
            raise

    def send(self, method: str, timeout: float = 60.0, **params) -> dict:
        self._id += 1
        my_id = self._id
        self._ws.send(json.dumps({"id": my_id, "method": method, "params": params}))
        t0 = time.time()
        while True:
            msg = json.loads(self._ws.recv(timeout=max(0.1, timeout - (time.time() - t0))))
            if msg.get("id") == my_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if msg.get("method") == "Runtime.consoleAPICalled":
                args = msg["params"].get("args", [])
                self.console.append(" ".join(str(a.get("value", a.get("description", ""))) for a in args))

    def goto(self, url: str) -> None:
        self.send("Page.navigate", url=url)

    def evaluate(self, expression: str, timeout: float = 60.0):
        r = self.send("Runtime.evaluate", timeout=timeout, expression=expression, awaitPromise=True,
                      returnByValue=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"javascript error: {r['exceptionDetails'].get('text')}")
        return r.get("result", {}).get("value")

    def wait_for_text(self, text: str, timeout: float = 30.0) -> bool:
        """Whether ``text`` appeared in the page's body within ``timeout`` seconds."""
        t0 = time.time()
        while time.time() - t0 < timeout:
            if self.evaluate(f"document.body && document.body.innerText.includes({json.dumps(text)})"):
                return True
            time.sleep(0.25)
        return False

    def hide_notifications(self) -> None:
        """Hide the page's notifications (viser's software-WebGL notice covers the canvas)."""
        self.evaluate("document.head.insertAdjacentHTML('beforeend', "
                      "'<style>.mantine-Notifications-root { display: none !important; }</style>')")

    def screenshot(self, path: Optional[Path] = None) -> bytes:
        png = base64.b64decode(self.send("Page.captureScreenshot", format="png")["data"])
        if path is not None:
            Path(path).write_bytes(png)
        return png

    def frame_rate(self, seconds: float = 3.0) -> float:
        """requestAnimationFrame callbacks per second over ``seconds`` (real time)."""
        js = ("new Promise(res => { let n = 0; const t0 = performance.now();"
              " function f(t) { n++; if (t - t0 < %d) requestAnimationFrame(f);"
              " else res(n / ((t - t0) / 1000)); } requestAnimationFrame(f); })" % int(seconds * 1000))
        return float(self.evaluate(js, timeout=seconds + 60))

    def close(self) -> None:
        ws = getattr(self, "_ws", None)
        if ws is not None:
            try:
                ws.close()
            except Exception:
                pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> "Chromium":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def canvas_std(png: bytes, box=None) -> float:
    """Standard deviation of the grey levels of a screenshot inside ``box``
    (left, top, right, bottom); default: the part of the canvas that viser's control
    panel (top right) and notifications (top left) do not cover."""
    import io

    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float32)
    h, w = img.shape
    x0, y0, x1, y1 = box or (0, int(0.25 * h), int(0.70 * w), h)
    return float(img[y0:y1, x0:x1].std())


def grey_ncc(png: bytes, reference, size: tuple[int, int] = (64, 48), skip_top: float = 0.1) -> float:
    """Normalised cross-correlation of a screenshot and a ``reference`` RGB image, both
    grey and resized to ``size`` (w, h), without their top ``skip_top`` (viser's
    connection badge). 1: alike up to brightness and contrast; ~0: unrelated."""
    import io

    import numpy as np
    from PIL import Image

    def grey(img: Image.Image) -> np.ndarray:
        g = np.asarray(img.convert("L").resize(size, Image.BOX), dtype=np.float64)
        g = g[int(round(skip_top * size[1])):].ravel()
        return g - g.mean()

    a, b = grey(Image.open(io.BytesIO(png))), grey(Image.fromarray(np.asarray(reference)[..., :3]))
    return float(a @ b / max(np.sqrt((a @ a) * (b @ b)), 1e-12))


def wait_rendered(browser: Chromium, min_std: float = 10.0, timeout: float = 30.0) -> tuple[bytes, float]:
    """Screenshots until the canvas region is not blank (std >= ``min_std``) or the time
    is up; the last one and its std."""
    t0 = time.time()
    while True:
        png = browser.screenshot()
        std = canvas_std(png)
        if std >= min_std or time.time() - t0 > timeout:
            return png, std
        time.sleep(0.5)


def wait_for_screenshot(browser: Chromium, ok, timeout: float = 60.0) -> bytes:
    """Screenshots until ``ok(png)`` holds or the time (a hang guard) is up; the last one."""
    t0 = time.time()
    while True:
        png = browser.screenshot()
        if ok(png) or time.time() - t0 > timeout:
            return png
        time.sleep(0.25)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("out", type=Path)
    ap.add_argument("--wait-text", default="Gaussians shown")
    ap.add_argument("--settle", type=float, default=3.0, help="seconds to wait after the scene drew")
    ap.add_argument("--fps", action="store_true")
    ap.add_argument("--size", default="1280x800")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    with Chromium(w, h) as b:
        b.goto(a.url)
        print("text:", b.wait_for_text(a.wait_text))
        _, std = wait_rendered(b)
        time.sleep(a.settle)
        b.screenshot(a.out)
        print(f"std {std:.1f} -> {a.out}")
        if a.fps:
            print(f"frame rate {b.frame_rate():.1f} fps (requestAnimationFrame)")
