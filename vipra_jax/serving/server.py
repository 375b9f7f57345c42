"""`PolicyServer`: a `Policy` behind openpi's websocket protocol, with requests of concurrent clients batched.

The protocol (docs/serving.md) is openpi's: on connect the server sends its metadata as one msgpack message; then
each binary message from the client is an observation (`request.py`) and each reply is a msgpack map with `actions`
(float32 [chunk, 7], un-normalised) and `server_timing` (`infer_ms`, `queue_ms`, `batch`, `padded_to`). A request
the server cannot act on gets one text frame `error: <field>: <what was expected>` and the connection stays open
(openpi's client raises on a text frame); the next request is served as usual. `GET /healthz` answers 200 OK.

Batching: requests that arrive within `window_ms` of the first one waiting (at most `max(batch_sizes)`) run as one
call of the jitted policy, padded to the smallest of `batch_sizes` that holds them, so nothing compiles while
serving: `start()` compiles every batch size before it reports ready. A connection has at most one request
waiting (a client waits for its reply), so once every open connection has one, no other can join and the batch
runs without waiting out the window: a lone client never waits for it.

The call is `Policy.jitted_chunk`, the one compiled call `Policy.act` makes: the weights flattened once at load,
frames, keys and proprio handed to it as numpy arrays, text rows kept on the device per batch of prompts (flattening
the nnx weight state on every call cost the host more than the dispatch; docs/serving.md, "Where the time goes").
The policy runs on one worker thread, so the
event loop keeps reading and checking requests while a batch computes. Each request carries (or is given) its own
PRNG key, so its chunk does not depend on the other requests of its batch.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import http
import logging
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
import websockets
import websockets.asyncio.server as ws_server

from vipra_jax.models.batch import Observation, Text
from vipra_jax.policy.policy import TEXT_CACHE as TEXT_CACHE  # the bound on kept text rows, re-exported
from vipra_jax.policy.policy import Policy
from vipra_jax.serving import request as request_lib
from vipra_jax.serving.request import Request, RequestError
from vipra_jax.serving.wire import WireError, packb, unpackb

log = logging.getLogger("vipra.serve")

PROTOCOL = "openpi-websocket/msgpack-numpy"
ACTION_MEANING = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
DEFAULT_BATCH_SIZES = (1, 2, 4, 8, 16, 32, 64)


@dataclass(frozen=True)
class ServeConfig:
    batch_sizes: tuple[int, ...] = DEFAULT_BATCH_SIZES  # compiled batch shapes; the largest is the biggest batch
    window_ms: float = 2.0  # how long the first waiting request waits for others to join its batch
    seed: int = 0  # keys of requests that bring none: (seed, request counter)
    api_key: str | None = None  # if set, clients must send `Authorization: Api-Key <key>`
    max_message_bytes: int = 4 * 2**20  # a larger frame closes its connection (websocket code 1009)

    def __post_init__(self):
        sizes = self.batch_sizes
        if not sizes or any(not isinstance(b, int) or b < 1 for b in sizes) or list(sizes) != sorted(set(sizes)):
            raise ValueError(f"serve: batch sizes: expected increasing ints >= 1, got {list(sizes)}")
        if not 0 <= self.window_ms <= 1000:
            raise ValueError(f"serve: window: expected 0..1000 ms, got {self.window_ms}")
        if self.max_message_bytes < 2**16:
            raise ValueError(f"serve: max message size: expected >= 65536 bytes, got {self.max_message_bytes}")


@dataclass
class _Pending:
    request: Request
    previous: np.ndarray  # frame t-1 as resolved for this connection
    key: np.ndarray
    arrived: float
    future: asyncio.Future


class PolicyServer:
    def __init__(self, policy: Policy, metadata: Mapping[str, Any], config: ServeConfig = ServeConfig()):
        self.policy, self.config = policy, config
        s = policy.image_size
        self.metadata = {
            "server": "vipra-jax",
            "protocol": PROTOCOL,
            "chunk_length": int(policy.action.horizon),
            "action_dim": int(policy.action.action_dim),
            "action_meaning": list(ACTION_MEANING[: policy.action.action_dim]),
            "action_units": "end-effector deltas in m and rad per control step; gripper +1 open, -1 close",
            "image_size": int(s),
            "observation": {
                "images": f"uint8 [2, {s}, {s}, 3]: RGB frames t-1 and t (or 'image')",
                "image": f"uint8 [{s}, {s}, 3]: frame t; t-1 is this connection's previous frame",
                "prompt": "str: the instruction",
                "state": f"float [{request_lib.STATE_DIM}]: proprio, "
                + ("required: this policy reads it" if policy.reads_proprio else "optional, unused by this policy"),
                "rng": "uint32 [2]: the noise key, optional (or 'seed': int)",
                "reset": "bool: a new episode, optional",
            },
            "batch_sizes": list(config.batch_sizes),
            "device": jax.devices()[0].device_kind,
            **metadata,
        }
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vipra-policy")
        self._connections = 0  # open connections past the handshake: at most one waiting request each
        self._counter = 0
        self._queue: asyncio.Queue[_Pending] | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.port: int | None = None
        self.stats = {"requests": 0, "errors": 0, "batches": 0}

    # ------------------------------------------------------------------ the policy, on its worker thread
    @property
    def _text(self) -> dict[tuple[str, ...], Text]:
        """The device text rows kept per batch of prompts (the policy's, shared with `Policy.act`)."""
        return self.policy._device_text

    def _text_rows(self, prompts: tuple[str, ...]) -> Text:
        return self.policy.device_text_rows(prompts)

    def _act(self, frames: np.ndarray, prompts: Sequence[str], keys: np.ndarray, proprio: np.ndarray | None):
        """`Policy.act` on requests that `request.parse_request` has checked: the same chunk, bit for bit."""
        obs = Observation(
            self._text_rows(tuple(prompts)),
            images=frames,
            proprio=None if proprio is None else np.asarray(proprio, np.float32),
        )
        return np.asarray(self.policy.jitted_chunk(obs, keys))

    def _infer(self, items: Sequence[_Pending]) -> tuple[np.ndarray, float, int]:
        n = len(items)
        size = next(b for b in self.config.batch_sizes if b >= n)
        pick = list(range(n)) + [n - 1] * (size - n)  # padding rows repeat the last request (results dropped)
        frames = np.empty((size, 2, *items[0].request.image.shape), np.uint8)  # one copy of each frame
        for row, i in enumerate(pick):
            frames[row, 0], frames[row, 1] = items[i].previous, items[i].request.image
        keys = np.stack([items[i].key for i in pick])
        prompts = [items[i].request.prompt for i in pick]
        proprio = np.stack([items[i].request.state for i in pick]) if self.policy.reads_proprio else None
        tic = time.perf_counter()
        actions = self._act(frames, prompts, keys, proprio)
        return actions[:n], 1000 * (time.perf_counter() - tic), size

    def warm_up(self) -> dict[int, float]:
        """Compile every batch size (seconds each); the server reports ready after this."""
        s = self.policy.image_size
        times = {}
        for b in self.config.batch_sizes:
            tic = time.perf_counter()
            frames = np.zeros((b, 2, s, s, 3), np.uint8)
            proprio = np.zeros((b, request_lib.STATE_DIM), np.float32) if self.policy.reads_proprio else None
            self._act(frames, ["warm up"] * b, np.zeros((b, 2), np.uint32), proprio)
            times[b] = time.perf_counter() - tic
        self._text.clear()  # the warm-up prompt is no client's
        return times

    # ------------------------------------------------------------------ the event loop
    async def _batches(self) -> None:
        loop = asyncio.get_running_loop()
        largest, window = self.config.batch_sizes[-1], self.config.window_ms / 1000
        while True:
            items = [await self._queue.get()]
            deadline = loop.time() + window
            while len(items) < min(largest, max(1, self._connections)):
                try:
                    items.append(self._queue.get_nowait())
                    continue
                except asyncio.QueueEmpty:
                    pass
                left = deadline - loop.time()
                if left <= 0:
                    break
                try:
                    items.append(await asyncio.wait_for(self._queue.get(), left))
                except TimeoutError:
                    break
            started = time.perf_counter()
            try:
                actions, infer_ms, size = await loop.run_in_executor(self._executor, self._infer, items)
            except Exception as e:  # a policy failure fails this batch's requests, not the server
                log.exception("policy failed on a batch of %d", len(items))
                for it in items:
                    if not it.future.done():
                        it.future.set_exception(RuntimeError(f"policy failed: {type(e).__name__}: {e}"))
                continue
            self.stats["batches"] += 1
            for it, a in zip(items, actions, strict=True):
                timing = {
                    "infer_ms": infer_ms,
                    "queue_ms": 1000 * (started - it.arrived),
                    "batch": len(items),
                    "padded_to": size,
                }
                if not it.future.done():  # its client may have gone
                    it.future.set_result((a, timing))

    def _key(self, req: Request) -> np.ndarray:
        if req.key is not None:
            return req.key
        self._counter += 1
        return np.array([self.config.seed, self._counter % 2**32], np.uint32)

    async def _handle(self, ws: ws_server.ServerConnection) -> None:
        peer = ws.remote_address
        log.info("connection from %s", peer)
        previous: np.ndarray | None = None  # this connection's last frame (for 'image' requests)
        counted = False
        try:
            await ws.send(packb(self.metadata))
            self._connections += 1
            counted = True
            async for message in ws:
                try:
                    req = request_lib.parse_request(unpackb(message), self.policy.image_size)
                    if self.policy.reads_proprio and req.state is None:
                        raise RequestError(
                            f"observation.state: this policy reads proprio; expected finite float "
                            f"[{request_lib.STATE_DIM}] (TCP xyz, quaternion wxyz, gripper), got none"
                        )
                except (WireError, RequestError) as e:
                    self.stats["errors"] += 1
                    log.warning("bad request from %s: %s", peer, e)
                    await ws.send(f"error: {e}")
                    continue
                if req.previous is not None:
                    prev = req.previous
                else:
                    prev = req.image if previous is None or req.reset else previous
                previous = req.image
                self.stats["requests"] += 1
                fut = asyncio.get_running_loop().create_future()
                await self._queue.put(_Pending(req, prev, self._key(req), time.perf_counter(), fut))
                try:
                    actions, timing = await fut
                except RuntimeError as e:
                    self.stats["errors"] += 1
                    await ws.send(f"error: {e}")
                    continue
                await ws.send(packb({"actions": np.asarray(actions, np.float32), "server_timing": timing}))
        except websockets.ConnectionClosed as e:
            why = f" ({e.rcvd.code}: {e.rcvd.reason})" if e.rcvd and e.rcvd.code not in (1000, 1001) else ""
            sent = f" (sent {e.sent.code}: {e.sent.reason})" if e.sent and e.sent.code not in (1000, 1001) else ""
            log.info("connection from %s closed%s%s", peer, why, sent)
        else:
            log.info("connection from %s closed", peer)
        finally:
            self._connections -= counted

    def _process_request(self, connection: ws_server.ServerConnection, request) -> Any:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        key = self.config.api_key
        if key is not None and request.headers.get("Authorization") != f"Api-Key {key}":
            log.warning("refused %s: no or a wrong API key", connection.remote_address)
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "a valid 'Authorization: Api-Key <key>' header\n")
        return None

    async def serve(self, host: str, port: int, ready: threading.Event | None = None) -> None:
        """Serve until `stop()`; `ready` is set once the socket listens (call `warm_up` first)."""
        self._loop = asyncio.get_running_loop()
        self._queue, self._stop = asyncio.Queue(), asyncio.Event()
        batches = asyncio.create_task(self._batches())
        async with ws_server.serve(
            self._handle,
            host,
            port,
            compression=None,
            max_size=self.config.max_message_bytes,
            process_request=self._process_request,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            log.info("serving %s on ws://%s:%d (ready)", self.metadata.get("artifact", "a policy"), host, self.port)
            if ready is not None:
                ready.set()
            await self._stop.wait()
        batches.cancel()

    def start(self, host: str = "127.0.0.1", port: int = 0, warm: bool = True) -> PolicyServer:
        """Warm up, then serve on a background thread; returns once it listens (`self.port`)."""
        if warm:
            self.warm_up()
        ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self.serve(host, port, ready)), daemon=True)
        self._thread.start()
        if not ready.wait(60):
            raise RuntimeError(f"serve: the server did not start listening on {host}:{port}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)
        self._executor.shutdown(wait=False)

    def __enter__(self) -> PolicyServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
