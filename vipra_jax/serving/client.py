"""`PolicyClient`: the robot side of the protocol (the same messages as `openpi_client.WebsocketClientPolicy`).

    client = PolicyClient("ws://gpu-box:8000", api_key=None)
    client.metadata["chunk_length"], client.metadata["image_size"]
    reply = client.infer({"images": frames_t1_t, "prompt": "put carrot on plate"})
    reply["actions"]  # float32 [14, 7]; reply["server_timing"]["infer_ms"]

A text frame from the server is an error about this request: `infer` raises `ServerError` with it, and the
connection stays usable. openpi's client works against the server as it is (docs/serving.md).
"""

from __future__ import annotations

import subprocess
import time
import urllib.request
from typing import Any

import websockets.sync.client as ws_client

from vipra_jax.serving.wire import packb, unpackb


class ServerError(RuntimeError):
    """The server's one-line answer to a request it could not act on."""


class PolicyClient:
    def __init__(self, uri: str, api_key: str | None = None, open_timeout: float = 10.0):
        self.uri = uri if uri.startswith("ws") else f"ws://{uri}"
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        conn = ws_client.connect(
            self.uri, compression=None, max_size=None, additional_headers=headers, open_timeout=open_timeout
        )
        self._ws = conn.__enter__()  # entered: websockets >= 17.1 warns about a connection used without `with`
        self.metadata: dict = unpackb(self._ws.recv())

    def infer(self, obs: dict[str, Any]) -> dict:
        self._ws.send(packb(obs))
        reply = self._ws.recv()
        if isinstance(reply, str):
            raise ServerError(reply)
        return unpackb(reply)

    def send_raw(self, data: bytes | str) -> dict | str:
        """One frame as given, and the server's answer (decoded, or the error text): for tests of bad frames."""
        self._ws.send(data)
        reply = self._ws.recv()
        return reply if isinstance(reply, str) else unpackb(reply)

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def wait_until_ready(host: str, port: int, proc: subprocess.Popen | None = None, timeout: float = 900) -> None:
    """Poll the server's `/healthz` until it answers 200 (it does once every batch size is compiled); raise
    `RuntimeError` if `proc` (the server's process) exits first or `timeout` seconds pass."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the server at {host}:{port} exited with {proc.returncode} before it was ready")
        try:
            with urllib.request.urlopen(f"http://{host}:{port}/healthz", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise RuntimeError(f"the server at {host}:{port} was not ready after {timeout:.0f} s")
