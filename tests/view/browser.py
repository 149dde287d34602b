"""A real headless browser for the view's tests: Debian's chromium, installed when missing (as
the container test installs its engine), driven over the DevTools protocol so that a page can
load for real seconds (a virtual-time screenshot ends before the viewer's WebAssembly starts),
with its console messages and exceptions kept.

WebGL comes from SwiftShader (chromium's software rasterizer): ``--use-angle=swiftshader
--enable-unsafe-swiftshader``; no GPU is needed.
"""
from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request

SWIFTSHADER = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader")


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


def ensure_chromium() -> tuple[str | None, str]:
    """The browser's path, installing Debian's ``chromium`` when it is missing; else None and
    why it cannot be installed here."""
    path = find_chromium()
    if path:
        return path, "present"
    if os.geteuid() != 0:
        return None, "chromium is not installed and this is not root (apt-get install -y chromium)"
    if not shutil.which("apt-get"):
        return None, "chromium is not installed and there is no apt-get"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    log = []
    for cmd in (["apt-get", "update"], ["apt-get", "install", "-y", "--no-install-recommends", "chromium"]):
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
        log.append(proc.stdout[-1500:] + proc.stderr[-1500:])
        if proc.returncode != 0 and cmd[1] == "install":
            return None, f"apt-get install chromium failed ({proc.returncode}):\n" + "\n".join(log)
    path = find_chromium()
    return (path, "installed") if path else (None, "apt-get installed chromium but no binary is on PATH")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Browser:
    """One headless chromium with one page, over the DevTools protocol (websocket-client)."""

    def __init__(self, binary: str, width: int = 1400, height: int = 900, flags=SWIFTSHADER):
        import websocket

        self._websocket = websocket
        self.port = _free_port()
        self.profile = tempfile.mkdtemp(prefix="bslam-chromium-")
        self.stderr = open(os.path.join(self.profile, "stderr.log"), "w")
        self.proc = subprocess.Popen(
            [binary, "--headless", "--no-sandbox", "--no-first-run", "--hide-scrollbars",
             f"--remote-debugging-port={self.port}", f"--user-data-dir={self.profile}",
             f"--window-size={width},{height}", *flags, "about:blank"],
            stdout=subprocess.DEVNULL, stderr=self.stderr)
        tabs = None
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and tabs is None:
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json", timeout=2))
            except OSError:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"chromium exited with {self.proc.returncode}: {self.stderr_text()}") from None
                time.sleep(0.2)
        if tabs is None:
            raise RuntimeError(f"chromium's DevTools did not answer: {self.stderr_text()}")
        page = next(t for t in tabs if t.get("type") == "page")
        self.ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=60)
        self._id = 0
        self.console: list[tuple[str, str]] = []  # (level, text)
        self.exceptions: list[str] = []
        self.loaded = False
        for domain in ("Runtime", "Log", "Page"):
            self.call(f"{domain}.enable")

    def stderr_text(self) -> str:
        self.stderr.flush()
        with open(self.stderr.name) as f:
            return f.read()[-2000:]

    def _event(self, m: dict) -> None:
        method, p = m.get("method"), m.get("params", {})
        if method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", []))
            self.console.append((p.get("type", ""), text))
        elif method == "Log.entryAdded":
            self.console.append((p["entry"].get("level", ""), p["entry"].get("text", "")))
        elif method == "Page.loadEventFired":
            self.loaded = True
        elif method == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            self.exceptions.append(f"{d.get('text')} {d.get('exception', {}).get('description', '')}")

    def call(self, method: str, **params) -> dict:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            m = json.loads(self.ws.recv())
            if m.get("id") == self._id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})
            self._event(m)

    def pump(self, seconds: float) -> None:
        """Let the page run for ``seconds`` of real time, collecting its events."""
        end = time.monotonic() + seconds
        self.ws.settimeout(0.25)
        try:
            while time.monotonic() < end:
                try:
                    self._event(json.loads(self.ws.recv()))
                except self._websocket.WebSocketTimeoutException:
                    pass
        finally:
            self.ws.settimeout(60)

    def open(self, url: str, timeout: float = 60.0) -> None:
        """Navigate and wait for the page's load event (a screenshot before it finds no page)."""
        self.loaded = False
        self.call("Page.navigate", url=url)
        end = time.monotonic() + timeout
        while not self.loaded and time.monotonic() < end:
            self.pump(0.5)

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        return r.get("result", {}).get("value")

    def screenshot(self, path: str) -> bytes:
        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        with open(path, "wb") as f:
            f.write(data)
        return data

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:
            pass
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.stderr.close()
        shutil.rmtree(self.profile, ignore_errors=True)
