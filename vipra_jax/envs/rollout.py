"""Batched closed-loop rollouts: `lax.scan` over control steps of `vmap`-ed environments, one jit for the lot."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Float, Int

from vipra_jax.envs import expert as expert_lib
from vipra_jax.envs.bridge import BridgeEnv, State


@struct.dataclass
class Trajectory:
    """Per-step records of a batch: frames/proprio before each action, the action, metrics after it."""

    image: Array | None  # [B, T, H, W, 3] uint8 (observation at t, before action t)
    proprio: Float[Array, "B T 8"]
    action: Float[Array, "B T 7"]
    success: Float[Array, "B T"]
    metrics: dict[str, Array]  # each [B, T]
    final: State  # the batch's state after the last step


def expert_rollout(
    env: BridgeEnv,
    key: Array,
    task: Int[Array, " B"],
    episode: Int[Array, " B"],
    num_steps: int,
    variant: int = 0,
    noise: float = 1.0,
) -> Trajectory:
    """Run the scripted expert on a batch of episodes (jit this; `num_steps`, `variant`, `noise` are static)."""
    batch = task.shape[0]
    k_reset, k_expert = jax.random.split(key)
    reset_keys = jax.random.split(k_reset, batch)
    states = jax.vmap(lambda k, t, e: env.reset(k, t, variant, e))(reset_keys, task, episode)
    experts = jax.vmap(lambda k: expert_lib.init(k, noise))(jax.random.split(k_expert, batch))
    return _scan(env, states, experts, lambda s, e: expert_lib.act(s, e, env.object_body, env.tcp_site), num_steps)


def policy_rollout(
    env: BridgeEnv, states: State, policy: Callable[[State, Any], tuple[Array, Any]], carry: Any, num_steps: int
) -> Trajectory:
    """Run `policy(state, carry) -> (action, carry)` (per env; it is vmapped) from already reset `states`."""
    return _scan(env, states, carry, policy, num_steps)


def _scan(env, states, carry, policy, num_steps) -> Trajectory:
    def one_step(c, _):
        s, pc = c
        action, pc = jax.vmap(policy)(s, pc)
        record = (s.obs.get("image"), s.obs["proprio"], action)
        s = jax.vmap(env.step)(s, action)
        return (s, pc), (*record, s.reward, s.metrics)

    (final, _), (image, proprio, action, success, metrics) = jax.lax.scan(
        one_step, (states, carry), None, length=num_steps
    )
    swap = lambda x: None if x is None else jnp.swapaxes(x, 0, 1)  # noqa: E731
    return Trajectory(swap(image), swap(proprio), swap(action), swap(success), jax.tree.map(swap, metrics), final)
