"""What a client sends: one observation per message, checked field by field before it reaches the policy.

An observation is a msgpack map (docs/serving.md):

| key      | type                        | meaning                                                              |
|----------|-----------------------------|----------------------------------------------------------------------|
| `images` | uint8 `[2, S, S, 3]`        | RGB frames t-1 and t (S: the policy's `image_size`)                  |
| `image`  | uint8 `[S, S, 3]`           | frame t only: t-1 is this connection's previous frame (t at the first) |
| `prompt` | str, 1..1000 characters     | the instruction                                                      |
| `state`  | float `[8]`, finite         | proprio (TCP xyz, quaternion wxyz, gripper); optional, unused by ViPRA |
| `rng`    | uint32 `[2]`                | the FM noise key (optional: the server draws one from its seed)      |
| `seed`   | int in [0, 2**32)           | or a seed for that key                                               |
| `reset`  | bool                        | a new episode: forget the previous frame before this one             |

Exactly one of `images` / `image`; any other key is refused (a misspelt key would otherwise be ignored silently).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from jaxtyping import Float, UInt8, UInt32

MAX_PROMPT = 1000
STATE_DIM = 8
KEYS = ("images", "image", "prompt", "state", "rng", "seed", "reset")


class RequestError(ValueError):
    """An observation the server cannot act on; the message names the field and what was expected."""


@dataclass(frozen=True)
class Request:
    image: UInt8[np.ndarray, "S S 3"]  # frame t
    previous: UInt8[np.ndarray, "S S 3"] | None  # frame t-1 when the client sent it
    prompt: str
    key: UInt32[np.ndarray, "2"] | None
    reset: bool
    state: Float[np.ndarray, "8"] | None


def _describe(x: Any) -> str:
    if isinstance(x, np.ndarray):
        return f"{x.dtype} {list(x.shape)}"
    return type(x).__name__


def _frames(x: Any, name: str, shape: tuple[int, ...], what: str) -> np.ndarray:
    if not isinstance(x, np.ndarray) or x.dtype != np.uint8 or x.shape != shape:
        raise RequestError(f"observation.{name}: expected uint8 {list(shape)} ({what}), got {_describe(x)}")
    return x


def parse_request(msg: Any, image_size: int) -> Request:
    """The `Request` in a decoded message, or `RequestError` naming the first bad field."""
    if not isinstance(msg, Mapping):
        raise RequestError(f"observation: expected a map of {', '.join(KEYS)}, got {type(msg).__name__}")
    unknown = sorted(str(k) for k in msg if k not in KEYS)
    if unknown:
        raise RequestError(f"observation.{unknown[0]}: not a key of the protocol (expected some of {', '.join(KEYS)})")
    s = image_size
    if ("images" in msg) == ("image" in msg):
        raise RequestError(
            f"observation: expected exactly one of 'images' (uint8 [2, {s}, {s}, 3]) and 'image' "
            f"(uint8 [{s}, {s}, 3]), got {'both' if 'images' in msg else 'neither'}"
        )
    if "images" in msg:
        pair = _frames(msg["images"], "images", (2, s, s, 3), "RGB frames t-1 and t")
        previous, image = pair[0], pair[1]
    else:
        previous, image = None, _frames(msg["image"], "image", (s, s, 3), "the RGB frame t")
    prompt = msg.get("prompt")
    if not isinstance(prompt, str) or not prompt.strip() or len(prompt) > MAX_PROMPT:
        got = f"{len(prompt)} characters" if isinstance(prompt, str) else _describe(prompt)
        raise RequestError(
            f"observation.prompt: expected the instruction, a str of 1..{MAX_PROMPT} characters, got {got}"
        )
    state = msg.get("state")
    if state is not None:
        if (
            not isinstance(state, np.ndarray)
            or state.dtype.kind != "f"
            or state.shape != (STATE_DIM,)
            or not np.isfinite(state).all()
        ):
            finite_shaped = isinstance(state, np.ndarray) and state.dtype.kind == "f" and state.shape == (STATE_DIM,)
            bad = " with non-finite values" if finite_shaped and not np.isfinite(state).all() else ""
            raise RequestError(
                f"observation.state: expected finite float [{STATE_DIM}] (TCP xyz, quaternion wxyz, gripper), "
                f"got {_describe(state)}{bad}"
            )
        state = state.astype(np.float32)
    key = msg.get("rng")
    if key is not None and (not isinstance(key, np.ndarray) or key.dtype != np.uint32 or key.shape != (2,)):
        raise RequestError(f"observation.rng: expected uint32 [2] (a JAX PRNG key's data), got {_describe(key)}")
    if "seed" in msg:
        seed = msg["seed"]
        if key is not None:
            raise RequestError("observation.seed: give 'rng' or 'seed', not both")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= int(seed) < 2**32:
            raise RequestError(f"observation.seed: expected an int in [0, 2**32), got {seed!r}")
        key = np.array([0, int(seed)], np.uint32)  # jax.random.PRNGKey(seed)'s data for seeds below 2**32
    reset = msg.get("reset", False)
    if not isinstance(reset, bool | np.bool_):
        raise RequestError(f"observation.reset: expected a bool, got {_describe(reset)}")
    return Request(image, previous, prompt, key, bool(reset), state)
