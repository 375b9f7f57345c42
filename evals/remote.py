"""The closed loop with the policy behind a server: `RemotePolicyAdapter`, a chunk policy whose chunks come over
the wire (an adapter: `PolicyClient` connections seen by the loop as a `ChunkPolicy`).

The evaluation is `evals.closed_loop.evaluate` unchanged (the same episodes, keys, physics and rendering); only the
policy's call leaves the jitted loop, through `jax.experimental.io_callback`, to `clients` websocket connections
("robots") that send their episodes' requests concurrently, so the server sees them as separate clients and
batches them. Each request carries the episode's noise key for this step, the one the in-process `PolicyAdapter`
uses, so the remote table can be compared with `make eval`'s for the same policy (docs/serving.md says how close).
"""

from __future__ import annotations

import concurrent.futures
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import io_callback

from evals.closed_loop import LoopObservation
from vipra_jax.serving.client import PolicyClient, ServerError


class RemotePolicyAdapter:
    """`ChunkPolicy` over a policy server; episode i of a batch is sent by client i % clients."""

    def __init__(self, uri: str, clients: int = 1, api_key: str | None = None):
        if clients < 1:
            raise ValueError(f"eval-remote: --clients: expected >= 1, got {clients}")
        self.clients = [PolicyClient(uri, api_key) for _ in range(clients)]
        meta = self.clients[0].metadata
        self.metadata = meta
        self.horizon = int(meta["chunk_length"])
        self.action_dim = int(meta["action_dim"])
        self.image_size = int(meta["image_size"])
        self._prompts: list[str] = []
        self._pool = concurrent.futures.ThreadPoolExecutor(clients, thread_name_prefix="vipra-robot")
        self.timings: list[dict] = []

    def weights(self):
        return ()

    def text(self, instructions: Sequence[str]):
        """Each episode's instruction as an index into a host table (the prompt travels as text)."""
        for s in instructions:
            if s not in self._prompts:
                self._prompts.append(s)
        return jnp.asarray([self._prompts.index(s) for s in instructions], jnp.int32)

    def init(self, keys, states):
        return ()

    def _chunks(self, frames: np.ndarray, prompt_ids: np.ndarray, keys: np.ndarray) -> np.ndarray:
        frames, prompt_ids, keys = np.asarray(frames), np.asarray(prompt_ids), np.asarray(keys)  # jax arrays here
        n = len(frames)
        out = np.zeros((n, self.horizon, self.action_dim), np.float32)

        def robot(c: int) -> list[dict]:
            timings = []
            for i in range(c, n, len(self.clients)):
                obs = {"images": frames[i], "prompt": self._prompts[int(prompt_ids[i])], "rng": keys[i]}
                try:
                    reply = self.clients[c].infer(obs)
                except ServerError as e:
                    raise RuntimeError(f"eval-remote: the server refused episode {i}'s request: {e}") from None
                out[i] = reply["actions"]
                timings.append(reply.get("server_timing", {}))
            return timings

        for t in self._pool.map(robot, range(len(self.clients))):
            self.timings += t
        return out

    def __call__(self, weights, obs: LoopObservation, carry):
        if obs.frames is None:
            raise ValueError("eval-remote: the policy needs pixels; the env was built with render=False")
        b = obs.frames.shape[0]
        shape = jax.ShapeDtypeStruct((b, self.horizon, self.action_dim), jnp.float32)
        keys = jax.random.key_data(obs.keys) if jnp.issubdtype(obs.keys.dtype, jax.dtypes.prng_key) else obs.keys
        chunk = io_callback(self._chunks, shape, obs.frames, obs.text, keys.astype(jnp.uint32))
        return chunk, carry

    def close(self) -> None:
        for c in self.clients:
            c.close()
        self._pool.shutdown(wait=False)
