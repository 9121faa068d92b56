"""Open an HTML page in headless Chromium (Debian's ``chromium``) through the DevTools protocol over a
pipe (``--remote-debugging-pipe``: no port, no extra package, no downloaded browser build) and report
what a reader would meet: images that did not load, videos without data, console errors and
exceptions, and a screenshot of the whole page."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def find_browser() -> str | None:
    return next((shutil.which(name) for name in BROWSERS if shutil.which(name)), None)


class _Pipe:
    """DevTools messages (JSON, each ended by a NUL byte) to and from a browser started with the pipe."""

    def __init__(self, browser: str, profile: Path):
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()

        # the browser reads commands on fd 3 and writes on fd 4: bash puts the pipes there (dash takes
        # only one-digit fd numbers)
        args = ["--headless=new", "--no-sandbox", "--disable-gpu", "--remote-debugging-pipe",
                "--allow-file-access-from-files", f"--user-data-dir={profile}", "--hide-scrollbars", "about:blank"]
        self.process = subprocess.Popen(
            ["bash", "-c", f'exec "$0" "$@" 3<&{to_browser_r} 4>&{from_browser_w}', browser, *args],
            pass_fds=(to_browser_r, from_browser_w), stdout=subprocess.DEVNULL,
            stderr=open(Path(profile) / "browser.log", "wb"))
        self.log = Path(profile) / "browser.log"
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buffer, self._next_id, self.events = b"", 0, []

    def send(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 60.0):
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.time() + timeout
        while time.time() < deadline:
            reply = self._read(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]
            self.events.append(reply)
        raise TimeoutError(method)

    def wait_for(self, method: str, timeout: float = 60.0) -> dict:
        deadline = time.time() + timeout
        for event in self.events:
            if event.get("method") == method:
                return event
        while time.time() < deadline:
            event = self._read(deadline)
            self.events.append(event)
            if event.get("method") == method:
                return event
        raise TimeoutError(method)

    def _read(self, deadline: float) -> dict:
        import select

        while b"\0" not in self._buffer:
            ready, _, _ = select.select([self._from_browser], [], [], max(0.0, deadline - time.time()))
            if not ready:
                raise TimeoutError("the browser said nothing")
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                tail = [line for line in self.log.read_text(errors="replace").splitlines() if "dbus" not in line]
                raise RuntimeError("the browser closed the pipe: " + " | ".join(tail[-5:]))
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def close(self):
        try:
            self.send("Browser.close", timeout=10)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
        for fd in (self._to_browser, self._from_browser):
            os.close(fd)


CHECK = """(() => {
  const images = Array.from(document.images);
  const videos = Array.from(document.querySelectorAll('video'));
  return JSON.stringify({
    images: images.length,
    broken: images.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.src.slice(0, 80)),
    videos: videos.length,
    silent: videos.filter(v => v.readyState < 1 || v.error).map(v => (v.currentSrc || '').slice(0, 80)),
    height: document.documentElement.scrollHeight, title: document.title,
    page_width: document.documentElement.scrollWidth, viewport_width: window.innerWidth});
})()"""


def open_page(path, browser: str, profile: Path, width: int = 1200) -> dict:
    """Load ``path`` and return ``images``, ``broken`` (sources of images that did not load), ``videos``,
    ``silent`` (videos without data), ``errors`` (console errors and exceptions), ``height``, ``title``,
    ``page_width`` and ``viewport_width`` (a page wider than its window overflows to the right) and
    ``screenshot`` (PNG bytes of the whole page)."""
    if not Path(path).is_file():
        raise FileNotFoundError(path)  # the browser would show its own error page instead
    Path(profile).mkdir(parents=True, exist_ok=True)
    pipe = _Pipe(browser, profile)
    try:
        target = pipe.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = pipe.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            pipe.send(f"{domain}.enable", session=session)
        pipe.send("Emulation.setDeviceMetricsOverride", {"width": width, "height": 900, "deviceScaleFactor": 1,
                                                         "mobile": False}, session=session)
        pipe.send("Page.navigate", {"url": Path(path).resolve().as_uri()}, session=session)
        pipe.wait_for("Page.loadEventFired")
        time.sleep(1.0)  # videos fetch their metadata after the load event
        found = json.loads(pipe.send("Runtime.evaluate", {"expression": CHECK, "returnByValue": True},
                                     session=session)["result"]["value"])
        shot = pipe.send("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True},
                         session=session)
        errors = []
        for event in pipe.events:
            method, params = event.get("method"), event.get("params", {})
            if method == "Runtime.exceptionThrown":
                errors.append(params["exceptionDetails"].get("text", "exception"))
            elif method == "Runtime.consoleAPICalled" and params.get("type") == "error":
                errors.append(" ".join(str(a.get("value", a.get("description", ""))) for a in params["args"]))
            elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
                errors.append(params["entry"].get("text", "error"))
        return {**found, "errors": errors, "screenshot": base64.b64decode(shot["data"])}
    finally:
        pipe.close()
