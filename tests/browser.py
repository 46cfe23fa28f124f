"""Headless Chromium for tests (`chromium_page`), and three.js in it (`viewer`): load GLBs with
tools/glb_viewer.html and read back what three.js made of them (its title: the skinned bounding
box and counts), or a screenshot.

Needs Debian's `chromium` and npm (three@0.170 is installed once into `.cache/three` of the
repository root, gitignored); `./dev.sh test-tools` installs all three. Chromium is driven over the
DevTools protocol with `websockets` (from uvicorn[standard]): `--dump-dom` with a virtual time
budget returns before three's Draco worker answers. When something is missing, tests are skipped, or
fail when the `CI` environment variable is set.
"""

import base64
import http.server
import json
import os
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request
from contextlib import contextmanager
from functools import partial
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / ".cache" / "three"
PACKAGES = ("three@0.170", "@pixiv/three-vrm@3.5.5")
VIEWERS = (ROOT / "tools" / "glb_viewer.html", ROOT / "tools" / "vrm_viewer.html")


def _unavailable(reason: str):
    if os.environ.get("CI"):
        pytest.fail(f"three.js in Chromium unavailable: {reason}")
    pytest.skip(f"three.js in Chromium unavailable: {reason}")


def chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        if shutil.which(name):
            return shutil.which(name)
    _unavailable("chromium is not installed (apt-get install chromium)")


def three_modules() -> Path:
    modules = CACHE / "node_modules"
    installed = [modules / "three" / "package.json", modules / "@pixiv/three-vrm/package.json"]
    if all(path.exists() for path in installed):
        return modules
    if shutil.which("npm") is None:
        _unavailable("npm is not installed")
    CACHE.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(["npm", "install", "--prefix", str(CACHE), "--no-audit", "--no-fund",
                             *PACKAGES], check=False, capture_output=True, text=True, timeout=300)
    if result.returncode != 0 or not all(path.exists() for path in installed):
        _unavailable(f"npm install failed: {result.stderr.strip()[-500:]}")
    return modules


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


class _Page:
    """One Chromium tab over the DevTools protocol; `events` keeps the events it sent (after
    `Network.enable`: every request the page made)."""

    def __init__(self, socket):
        self.socket, self.next_id, self.events = socket, 0, []

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        self.socket.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv(timeout=60))
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            if "method" in message:
                self.events.append(message)

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page."""
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result["result"].get("value")

    def title(self) -> str:
        return self.evaluate("document.title")

    def wait_for(self, expression: str, seconds: float = 60.0):
        """The first truthy value of expression, polled until the deadline."""
        deadline = time.time() + seconds
        while time.time() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(0.1)
        raise AssertionError(f"not within {seconds} s: {expression}")

    def screenshot(self, path: Path) -> None:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        Path(path).write_bytes(base64.b64decode(data))


class Viewer:
    """Serves a folder of GLBs beside the viewer and three.js; `load(name)` opens one."""

    def __init__(self, folder: Path, page: _Page, port: int):
        self.folder, self.page, self.port = folder, page, port

    def load(self, data: bytes, name: str = "asset.glb", checker: bool = False,
             seconds: float = 60.0) -> dict:
        """three.js's report on a GLB: {"min", "max" (skinned box), "meshes", "skinned",
        "vertices", "uvs", "bones"}; raises on a loader error."""
        return self._open("glb_viewer.html", data, name,
                          "&tex=checker" if checker else "", seconds)

    def load_vrm(self, data: bytes, name: str = "avatar.vrm", seconds: float = 60.0) -> dict:
        """three-vrm's report on a VRM: {"version", "name", "license", "found" and "missing"
        (required) humanoid bones, "joints" (world positions of the arms', hips' and head's),
        "min", "max"}; raises on a loader error."""
        return self._open("vrm_viewer.html", data, name, "", seconds)

    def _open(self, viewer_page: str, data: bytes, name: str, query: str, seconds: float
              ) -> dict:
        (self.folder / name).write_bytes(data)
        self.page.call("Page.navigate",
                       url=f"http://127.0.0.1:{self.port}/{viewer_page}?f={name}{query}")
        deadline = time.time() + seconds
        while time.time() < deadline:
            title = self.page.title()
            if title.startswith("done "):
                return json.loads(title[5:])
            if title.startswith("error "):
                raise AssertionError(f"{viewer_page} could not load {name}: {title[6:]}")
            time.sleep(0.1)
        raise AssertionError(f"{viewer_page} did not finish loading {name} in {seconds} s")

    def screenshot(self, path: Path) -> None:
        self.page.screenshot(path)


# Flags for headless Chromium on these machines: without the background-networking ones it
# keeps trying (and failing) to reach Google's hosts at every start.
QUIET_FLAGS = ["--headless", "--no-sandbox", "--no-first-run", "--disable-quic",
               "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# Every host name resolves to nothing, loopback excepted: a page that needs a CDN shows it.
OFFLINE_FLAGS = ["--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1"]
WEBGL_FLAGS = ["--enable-unsafe-swiftshader", "--use-angle=swiftshader"]


@contextmanager
def chromium_page(width: int = 900, height: int = 600, flags: tuple[str, ...] = ()):
    """A headless Chromium tab (a _Page) with the viewport width x height."""
    from websockets.sync.client import connect

    binary = chromium()
    # Chromium's helper processes may still write the profile's cache after the browser is
    # gone (a fresh-clone CI run: "Directory not empty: 'Cache_Data'" in the clean-up)
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
        process = subprocess.Popen(
            [binary, *QUIET_FLAGS, *flags, f"--window-size={width},{height}",
             "--remote-debugging-port=0", f"--user-data-dir={tmp}/profile", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            port = None
            deadline = time.time() + 60
            while port is None and time.time() < deadline:
                line = process.stderr.readline()
                found = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
                if found:
                    port = int(found.group(1))
                elif not line and process.poll() is not None:
                    break
            if port is None:
                raise RuntimeError("Chromium did not open its DevTools port")
            threading.Thread(target=lambda: process.stderr.read(), daemon=True).start()
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list") as response:
                target = next(t for t in json.load(response) if t["type"] == "page")
            with connect(target["webSocketDebuggerUrl"], max_size=None) as socket:
                page = _Page(socket)
                # headless windows keep room for absent toolbars: set the viewport itself
                page.call("Emulation.setDeviceMetricsOverride", width=width, height=height,
                          deviceScaleFactor=1, mobile=False)
                yield page
        finally:
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()


@contextmanager
def viewer():
    """A Chromium tab on a local server of a temporary folder holding the viewer and three."""
    modules = three_modules()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "site"
        folder.mkdir()
        for viewer_page in VIEWERS:
            shutil.copy(viewer_page, folder / viewer_page.name)
        (folder / "node_modules").symlink_to(modules)
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0),
                                                 partial(_Quiet, directory=str(folder)))
        threading.Thread(target=server.serve_forever, daemon=True).start()
        try:
            with chromium_page(900, 600, tuple(WEBGL_FLAGS)) as page:  # the viewer's canvas
                yield Viewer(folder, page, server.server_address[1])
        finally:
            server.shutdown()
            server.server_close()
