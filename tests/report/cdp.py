"""A small Chrome DevTools Protocol client: start headless Chromium, open a page, collect what
the page complained about (exceptions, console errors, log errors), read its images, take a
screenshot. Speaks CDP over the `websockets` package's synchronous client.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from websockets.sync.client import connect


def find_chromium() -> str | None:
    """$QUOVLA_CHROMIUM, else the Debian package's binary (or another Chromium on PATH)."""
    env = os.environ.get("QUOVLA_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


@dataclass
class PageResult:
    """What a page did while it loaded."""

    errors: list[str] = field(default_factory=list)
    images: list[dict] = field(default_factory=list)
    info: dict = field(default_factory=dict)


class Browser:
    """A headless Chromium with a DevTools websocket; use as a context manager."""

    def __init__(self, binary: str, timeout: float = 60.0) -> None:
        self.binary = binary
        self.timeout = timeout
        self.profile = tempfile.mkdtemp(prefix="quovla-chromium-")
        self.proc: subprocess.Popen | None = None
        self.ws = None
        self.stack = contextlib.ExitStack()
        self.next_id = 0

    def __enter__(self) -> "Browser":
        # --remote-debugging-port=0: Chromium picks a free port and writes it (and the
        # browser's websocket path) to DevToolsActivePort in the profile folder.
        args = [
            self.binary,
            "--headless",
            "--no-sandbox",  # CI runs as root, where Chromium's sandbox refuses to start
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            "--no-default-browser-check",
            "--hide-scrollbars",
            f"--user-data-dir={self.profile}",
            "--remote-debugging-port=0",
            "--remote-debugging-address=127.0.0.1",
            "about:blank",
        ]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        port_file = Path(self.profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout
        while True:
            if port_file.is_file():
                lines = port_file.read_text().split()
                if len(lines) >= 2:
                    break
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode(errors="replace")[-3000:] if self.proc.stderr else ""
                raise RuntimeError(f"chromium exited {self.proc.returncode} before listening:\n{err}")
            if time.monotonic() > deadline:
                raise RuntimeError("chromium did not open its DevTools port in time")
            time.sleep(0.05)
        port, path = lines[0], lines[1]
        self.ws = self.stack.enter_context(
            connect(f"ws://127.0.0.1:{port}{path}", max_size=64 * 1024 * 1024, open_timeout=self.timeout))
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.stack.close()
        except Exception:
            pass
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        shutil.rmtree(self.profile, ignore_errors=True)

    def _send(self, method: str, params: dict | None = None, session: str | None = None) -> int:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self.ws.send(json.dumps(msg))
        return self.next_id

    def _recv(self, deadline: float) -> dict:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("no answer from chromium in time")
        return json.loads(self.ws.recv(timeout=left))

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             events: list | None = None) -> dict:
        """Sends a command and waits for its answer; events that arrive meanwhile go to `events`."""
        want = self._send(method, params, session)
        deadline = time.monotonic() + self.timeout
        while True:
            msg = self._recv(deadline)
            if msg.get("id") == want:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if events is not None and "method" in msg:
                events.append(msg)

    def open(self, url: str, width: int = 1200, height: int = 900,
             screenshot: Path | None = None, screenshot_height: int | None = None) -> PageResult:
        """Loads `url` in a new tab and reports its errors and images; optionally saves a PNG
        screenshot of the top `screenshot_height` CSS pixels at half scale."""
        events: list[dict] = []
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable", session=session, events=events)
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
                  session=session, events=events)
        self.call("Page.navigate", {"url": url}, session=session, events=events)
        deadline = time.monotonic() + self.timeout
        while not any(e.get("method") == "Page.loadEventFired" for e in events):
            msg = self._recv(deadline)
            if "method" in msg:
                events.append(msg)
        # Data-URI images decode asynchronously: wait until every one has settled.
        probe = """
            (async () => {
              await Promise.all([...document.images].map(i => i.decode().catch(() => null)));
              return JSON.stringify({
                images: [...document.images].map(i => ({
                  alt: i.alt, complete: i.complete, naturalWidth: i.naturalWidth,
                  naturalHeight: i.naturalHeight, src: i.src.slice(0, 40)})),
                title: document.title,
                sections: document.querySelectorAll('section').length,
                missing: document.querySelectorAll('.missing').length,
                flags: document.querySelectorAll('ul.flags li').length,
                height: document.documentElement.scrollHeight,
              });
            })()
        """
        value = self.call("Runtime.evaluate", {"expression": probe, "awaitPromise": True,
                                               "returnByValue": True}, session=session, events=events)
        if "exceptionDetails" in value:
            raise RuntimeError(f"the probe failed: {value['exceptionDetails']}")
        data = json.loads(value["result"]["value"])
        # Let late console messages arrive.
        self.call("Runtime.evaluate", {"expression": "1"}, session=session, events=events)
        result = PageResult(images=data.pop("images"), info=data)
        for e in events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.exceptionThrown":
                d = p.get("exceptionDetails", {})
                result.errors.append(f"exception: {d.get('text')} {d.get('exception', {}).get('description', '')}")
            elif m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                args = " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", []))
                result.errors.append(f"console.{p.get('type')}: {args}")
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                entry = p["entry"]
                result.errors.append(f"log ({entry.get('source')}): {entry.get('text')} {entry.get('url', '')}")
        if screenshot is not None:
            h = min(screenshot_height or data["height"], data["height"])
            shot = self.call("Page.captureScreenshot", {
                "format": "png", "captureBeyondViewport": True,
                "clip": {"x": 0, "y": 0, "width": width, "height": h, "scale": 0.5}},
                session=session, events=events)
            screenshot.write_bytes(base64.b64decode(shot["data"]))
        self.call("Target.closeTarget", {"targetId": target})
        return result
