"""Batched closed-loop rollouts: `lax.scan` over control steps of `vmap`-ed environments, one jit for the lot.

With native physics (`native.NativeEnv`) the same loop runs on the host: per control step one jitted call for the
policy and the action's physics inputs, the substeps in MuJoCo C, one jitted call for metrics and observation.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Float, Int

from vipra_jax.envs import expert as expert_lib
from vipra_jax.envs.bridge_env import BridgeEnv, State
from vipra_jax.envs.native import NativeEnv, host_scan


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
    states = jax.vmap(lambda k, t, e: env.reset_to(k, t, variant, e))(reset_keys, task, episode)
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


class NativeRollout:
    """`policy_rollout` for a `NativeEnv`: `policy(state, carry) -> (action, carry)` per env, jitted once here."""

    def __init__(self, native: NativeEnv, policy: Callable[[State, Any], tuple[Array, Any]]):
        self.native = native
        env = native.env

        @jax.jit
        def decide(c):
            s, pc = c
            action, pc = jax.vmap(policy)(s, pc)
            info, command = jax.vmap(env.command)(s, action)
            return (s, pc, info, (s.obs.get("image"), s.obs["proprio"], action)), command

        @jax.jit
        def settle(c, data):
            s, pc, info, record = c
            s = jax.vmap(env.advance)(s, info, data)
            return (s, pc), (*record, s.reward, s.metrics)

        self._decide, self._settle = decide, settle

    def __call__(self, states: State, carry: Any, num_steps: int) -> Trajectory:
        (final, _), (image, proprio, action, success, metrics) = host_scan(
            self._decide, self.native.physics, self._settle, (states, carry), num_steps
        )
        swap = lambda x: None if x is None else np.swapaxes(x, 0, 1)  # noqa: E731
        return Trajectory(swap(image), swap(proprio), swap(action), swap(success), jax.tree.map(swap, metrics), final)


def native_expert_rollout(
    native: NativeEnv,
    key: Array,
    task: Int[Array, " B"],
    episode: Int[Array, " B"],
    num_steps: int,
    variant: int = 0,
    noise: float = 1.0,
) -> Trajectory:
    """`expert_rollout` on native physics: the same keys, layouts and expert, the physics in MuJoCo C."""
    env, batch = native.env, task.shape[0]
    k_reset, k_expert = jax.random.split(key)
    reset_keys = jax.random.split(k_reset, batch)
    zeros = jnp.zeros(batch, jnp.int32)
    states = native.reset_to(reset_keys, task, zeros + variant, episode, zeros)
    experts = jax.vmap(lambda k: expert_lib.init(k, noise))(jax.random.split(k_expert, batch))
    run = NativeRollout(native, lambda s, e: expert_lib.act(s, e, env.object_body, env.tcp_site))
    return run(states, experts, num_steps)
