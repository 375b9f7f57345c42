"""Headless Chromium over the DevTools protocol, for tests that load a page as a user's browser would.

`load_page(path)` opens a local HTML file in Debian's `chromium` (`make browser` installs it), waits for the load
event, runs a script in the page, and returns the console errors and uncaught exceptions it logged, the script's
value and a full-page PNG screenshot. The protocol is JSON over a websocket (`websockets` is a dependency).
"""

from __future__ import annotations

import base64
import contextlib
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from websockets.sync.client import connect

CHROMIUM = os.environ.get("CHROMIUM", "chromium")


def chromium() -> str | None:
    """The browser's path, or None where it is not installed."""
    return shutil.which(CHROMIUM)


@dataclass
class PageRun:
    errors: list[str] = field(default_factory=list)  # console.error calls, uncaught exceptions, error log entries
    value: object = None  # what the script returned (JSON)
    screenshot: bytes = b""  # PNG


def _devtools_port(proc: subprocess.Popen, deadline: float) -> int:
    for line in proc.stderr:  # "DevTools listening on ws://127.0.0.1:PORT/devtools/browser/<id>"
        m = re.search(r"DevTools listening on ws://[\d.]+:(\d+)/", line)
        if m:
            return int(m.group(1))
        if time.monotonic() > deadline:
            break
    raise RuntimeError(f"{CHROMIUM} did not open its DevTools port (exit {proc.poll()})")


def load_page(path: str | os.PathLike[str], script: str, width: int = 1280, timeout: float = 90.0) -> PageRun:
    """Open `path`, wait for its load event, evaluate `script` (an expression; a promise is awaited)."""
    deadline = time.monotonic() + timeout
    # Chromium's helper processes (renderer, zygote, crashpad) outlive a kill of the browser alone and keep writing
    # into the profile while it is removed ("Directory not empty: 'Default'"): start it as its own process group
    # and kill the group; a file written after that does not fail the test
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as profile:
        cmd = [
            chromium() or CHROMIUM,
            "--headless=new",
            "--no-sandbox",  # as root (CI runs as root)
            "--disable-gpu",
            "--no-first-run",
            "--autoplay-policy=no-user-gesture-required",
            f"--user-data-dir={profile}",
            "--remote-debugging-port=0",
            f"--window-size={width},900",
            "about:blank",
        ]
        proc = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
        )
        try:
            port = _devtools_port(proc, deadline)
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
                page = next(t for t in json.load(r) if t["type"] == "page")
            return _drive(page["webSocketDebuggerUrl"], Path(path).resolve().as_uri(), script, deadline)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _drive(ws_url: str, url: str, script: str, deadline: float) -> PageRun:
    run = PageRun()
    ids = itertools.count(1)
    with connect(ws_url, max_size=None, open_timeout=10) as ws:

        def wait_for(pred):
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"{url}: the page did not answer in time")
                msg = json.loads(ws.recv(timeout=left))
                method, params = msg.get("method"), msg.get("params", {})
                if method == "Runtime.consoleAPICalled" and params["type"] in ("error", "assert"):
                    run.errors.append(" ".join(str(a.get("value", a.get("description"))) for a in params["args"]))
                elif method == "Runtime.exceptionThrown":
                    d = params["exceptionDetails"]
                    run.errors.append(d.get("exception", {}).get("description") or d.get("text", "exception"))
                elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
                    run.errors.append(f"{params['entry'].get('source')}: {params['entry']['text']}")
                if pred(msg):
                    return msg

        def call(method, **params):
            i = next(ids)
            ws.send(json.dumps({"id": i, "method": method, "params": params}))
            reply = wait_for(lambda m: m.get("id") == i)
            if "error" in reply:
                raise RuntimeError(f"{method}: {reply['error']}")
            return reply["result"]

        for domain in ("Page", "Runtime", "Log"):
            call(f"{domain}.enable")
        call("Page.navigate", url=url)
        wait_for(lambda m: m.get("method") == "Page.loadEventFired")
        res = call("Runtime.evaluate", expression=script, awaitPromise=True, returnByValue=True)
        if "exceptionDetails" in res:
            run.errors.append(f"test script: {res['exceptionDetails'].get('text')}")
        run.value = res.get("result", {}).get("value")
        shot = call("Page.captureScreenshot", format="png", captureBeyondViewport=True)
        run.screenshot = base64.b64decode(shot["data"])
    return run
