"""Headless Chromium driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``): no port, no
WebSocket library, only the standard library. Used by tests/test_page.py and tests/test_brain.py (through
:func:`chromium_or_skip`), and as a script to take the README's screenshot with the same code::

    python tests/headless.py demo_out/page/index.html --screenshot docs/figures/page.png

What one visit records (:func:`visit`): console errors and uncaught exceptions (the page's and its frames'),
every request the page or a frame attempted whose scheme is not ``file:``/``data:``/``about:``, each ``<img>``'s
decoded width, the text the flatmap hover shows for a voxel the mouse is moved onto, and a screenshot.
"""
from __future__ import annotations

import base64
import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

LOCAL_SCHEMES = ("file:", "data:", "about:", "blob:", "chrome-error:")


REQUIRE_BROWSER = "P2V_REQUIRE_BROWSER"  # set (to anything but "" or "0") by .ci/run


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def chromium_or_skip() -> str:
    """The chromium executable; without one, skip the calling test with the reason, or fail it where
    ``P2V_REQUIRE_BROWSER`` is set: CI sets it, so that a browser that could not be installed turns CI red instead
    of leaving every browser check skipped behind a green run, while a user's ``make test`` without chromium
    still skips and says why."""
    import pytest

    executable = find_chromium()
    if executable is not None:
        return executable
    reason = "chromium not found (apt-get install chromium; .ci/run installs it)"
    if os.environ.get(REQUIRE_BROWSER, "") not in ("", "0"):
        pytest.fail(f"{reason}, and {REQUIRE_BROWSER} is set: the browser tests must run here", pytrace=False)
    pytest.skip(reason)


class Browser:
    """One headless Chromium; :meth:`call` sends a command and waits for its answer, keeping every event."""

    def __init__(self, executable: str, width: int = 1280, height: int = 900):
        self.profile = tempfile.mkdtemp(prefix="p2v-chromium-")
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        # the browser's ends above fd 9, so the redirections below cannot overwrite one with the other
        to_browser_r, from_browser_w = (self._above(fd) for fd in (to_browser_r, from_browser_w))
        args = ["--headless", "--disable-gpu", "--no-sandbox", "--remote-debugging-pipe", "--no-first-run",
                "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--metrics-recording-only", "--mute-audio",
                f"--user-data-dir={self.profile}", f"--window-size={width},{height}", "about:blank"]
        # the protocol's pipe is fd 3 (commands in) and fd 4 (answers out) of the browser
        self.process = subprocess.Popen(
            ["bash", "-c", f'exec "$0" "$@" 3<&{to_browser_r} 4>&{from_browser_w}', executable, *args],
            pass_fds=(to_browser_r, from_browser_w), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buffer = b""
        self._next_id = 0
        self.events: list[dict] = []

    @staticmethod
    def _above(fd: int, lowest: int = 10) -> int:
        import fcntl

        high = fcntl.fcntl(fd, fcntl.F_DUPFD, lowest)
        os.close(fd)
        return high

    def _read_message(self, deadline: float) -> dict:
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_browser], [], [], left)[0]:
                raise TimeoutError("no answer from chromium")
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def call(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 60.0) -> dict:
        self._next_id += 1
        mine = self._next_id  # events handled while waiting may send messages of their own
        message = {"id": mine, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            answer = self._read_message(deadline)
            if answer.get("id") == mine:
                if "error" in answer:
                    raise RuntimeError(f"{method}: {answer['error']}")
                return answer.get("result", {})
            self._on_event(answer)

    def wait_for(self, method: str, timeout: float = 60.0) -> dict:
        """The first event ``method`` not yet seen (including those that came while waiting for answers)."""
        deadline = time.monotonic() + timeout
        for event in self.events:
            if event.get("method") == method and not event.get("_taken"):
                event["_taken"] = True
                return event
        while True:
            event = self._read_message(deadline)
            self._on_event(event)
            if event.get("method") == method:
                event["_taken"] = True
                return event

    def _on_event(self, event: dict) -> None:
        if "method" not in event:  # the answer to a message sent by _send_quietly
            return
        self.events.append(event)
        if event.get("method") == "Target.attachedToTarget":  # a frame of its own (e.g. a sandboxed iframe)
            session = event["params"]["sessionId"]
            for method in ("Runtime.enable", "Log.enable", "Network.enable"):
                self._send_quietly(method, session)
            self._send_quietly("Runtime.runIfWaitingForDebugger", session)

    def _send_quietly(self, method: str, session: str) -> None:
        self._next_id += 1
        os.write(self._to_browser, json.dumps({"id": self._next_id, "method": method, "params": {},
                                               "sessionId": session}).encode() + b"\0")

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout=10)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        for fd in (self._to_browser, self._from_browser):
            try:
                os.close(fd)
            except OSError:
                pass
        shutil.rmtree(self.profile, ignore_errors=True)


@dataclass
class Visit:
    errors: list[str] = field(default_factory=list)  # console errors, uncaught exceptions, error log entries
    requests: list[str] = field(default_factory=list)  # every URL requested that is not local
    images: list[dict] = field(default_factory=list)  # alt, naturalWidth, naturalHeight, decoded
    hover: dict = field(default_factory=dict)  # voxel, expected (from the page's data), readout, tooltip
    screenshot: bytes = b""


def _evaluate(browser: Browser, session: str, expression: str):
    result = browser.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                               "awaitPromise": True}, session)
    if "exceptionDetails" in result:
        raise RuntimeError(f"page script failed: {result['exceptionDetails']}")
    return result["result"].get("value")


HOVER_TARGET = """((voxel) => {
  const im = document.querySelector('img[data-voxels]');
  const d = JSON.parse(document.getElementById(im.getAttribute('data-voxels')).textContent);
  const k = voxel === null ? d.test_r.findIndex(r => r !== null) : d.voxel.indexOf(voxel);
  im.scrollIntoView({block: 'center'});
  const rect = im.getBoundingClientRect();
  return {voxel: d.voxel[k], roi: d.roi[k], test_r: d.test_r[k], best_layer: d.best_layer[k],
          x: rect.left + d.px[k] * rect.width / im.naturalWidth, y: rect.top + d.py[k] * rect.height / im.naturalHeight,
          readout: im.getAttribute('data-readout')};
})"""


def visit(page: str | Path, executable: str, width: int = 1280, height: int = 900, hover: bool = True,
          voxel: int | None = None, scroll_to: str | None = None) -> Visit:
    """Open ``page`` from ``file://``; record what :class:`Visit` holds. The mouse is moved onto ``voxel`` (default:
    the first fitted one) of the page's first flatmap, at the position the page's own data gives for it; the
    screenshot is of the viewport there, or at the element ``scroll_to`` (a CSS selector) names."""
    url = Path(page).resolve().as_uri()
    browser = Browser(executable, width, height)
    out = Visit()
    try:
        target = browser.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = browser.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for method in ("Page.enable", "Runtime.enable", "Log.enable", "Network.enable"):
            browser.call(method, session=session)
        browser.call("Target.setAutoAttach", {"autoAttach": True, "waitForDebuggerOnStart": False, "flatten": True},
                     session)
        browser.call("Emulation.setDeviceMetricsOverride", {"width": width, "height": height,
                                                            "deviceScaleFactor": 1, "mobile": False}, session)
        browser.call("Page.navigate", {"url": url}, session)
        browser.wait_for("Page.loadEventFired")
        out.images = _evaluate(browser, session, """Promise.all(Array.from(document.images).map(im =>
            im.decode().then(() => true, () => false).then(ok => ({alt: im.alt, decoded: ok,
            naturalWidth: im.naturalWidth, naturalHeight: im.naturalHeight}))))""")
        if hover:
            spot = _evaluate(browser, session, f"{HOVER_TARGET}({json.dumps(voxel)})")
            browser.call("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": spot["x"], "y": spot["y"]}, session)
            shown = _evaluate(browser, session, f"""({{readout: document.getElementById({json.dumps(spot['readout'])}).textContent,
                tooltip: document.getElementById('p2v-tip').hidden ? '' : document.getElementById('p2v-tip').textContent}})""")
            out.hover = {**spot, **shown}
        if scroll_to:
            _evaluate(browser, session, f"document.querySelector({json.dumps(scroll_to)}).scrollIntoView()")
        time.sleep(1.0)  # let late frames (a viewer's canvas) paint
        shot = browser.call("Page.captureScreenshot", {"format": "png"}, session)
        out.screenshot = base64.b64decode(shot["data"])
        browser.call("Runtime.evaluate", {"expression": "1"}, session)  # drain the events sent so far
    finally:
        browser.close()
    for event in browser.events:
        method, params = event.get("method"), event.get("params", {})
        if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            out.errors.append("console: " + " ".join(str(a.get("value", a.get("description", ""))) for a in params["args"]))
        elif method == "Runtime.exceptionThrown":
            details = params["exceptionDetails"]
            out.errors.append("exception: " + details.get("exception", {}).get("description", details.get("text", "")))
        elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
            out.errors.append(f"log: {params['entry']['text']} ({params['entry'].get('url', '')})")
        elif method == "Network.requestWillBeSent":
            request_url = params["request"]["url"]
            if not request_url.startswith(LOCAL_SCHEMES):
                out.requests.append(request_url)
    return out


def main(argv: list[str]) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("page", type=Path)
    parser.add_argument("--screenshot", type=Path, required=True)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=900)
    parser.add_argument("--voxel", type=int, default=None, help="voxel to hover (default: the first fitted one)")
    parser.add_argument("--scroll-to", default=None, help="CSS selector of the element to screenshot at")
    args = parser.parse_args(argv)
    executable = find_chromium()
    if executable is None:
        print("chromium not found (apt-get install chromium)", file=sys.stderr)
        return 2
    result = visit(args.page, executable, args.width, args.height, voxel=args.voxel, scroll_to=args.scroll_to)
    args.screenshot.parent.mkdir(parents=True, exist_ok=True)
    args.screenshot.write_bytes(result.screenshot)
    print(json.dumps({"errors": result.errors, "requests": result.requests, "hover": result.hover,
                      "images": len(result.images)}, indent=1))
    return 0 if not result.errors and not result.requests else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
