"""brax's training wrappers around the env contract: `wrap_for_brax_training`, the `wrap_env_fn` of brax's trainers.

brax's `VmapWrapper` and `EpisodeWrapper` (and, inside its evaluator, `EvalWrapper`) take the env as it is. brax's
`AutoResetWrapper` does not fit: it restores `state.pipeline_state` (this `State` keeps its physics in `data`, as
Playground's does) and leaves the old episode's `info`, where the env keeps its step counter, layout and TCP target.
An episode reset that way would run on the old layout's bookkeeping, and once the counter passed the task's step
limit every step would be `done`. Playground's `BraxAutoResetWrapper` restores `data` and `obs` but likewise keeps
`info` unless `full_reset`, which then also overwrites the episode wrapper's running sums. `AutoResetWrapper` below
restores `data`, `obs` and exactly the env's own `info` keys, from the cached first state (brax's default: every
episode of a world replays its first layout) or from a fresh `reset` (each episode a new draw, one reset per step).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Wrapper
from brax.envs.wrappers import training as brax_training
from jaxtyping import Array, Float

from vipra_jax.envs.control import ControlLimits

FIRST = "AutoReset_first"  # info key: the cached first state's data, obs and env info
RNG = "AutoReset_rng"  # info key: the keys of the next full resets


def action_scale(limits: ControlLimits, rotate: tuple[bool, bool, bool] = (True, True, True)) -> np.ndarray:
    """Per-dimension scale from [-1, 1] to the env's action units: the control limits, 0 for a frozen rotation axis.

    A tanh policy's output saturates the env's clamp (5 cm, 0.25 rad a step) at |a| >= 0.05 without it.
    """
    rot = [limits.max_rotation if r else 0.0 for r in rotate]
    return np.array([limits.max_translation] * 3 + rot + [1.0], np.float32)


class ScaledActions(Wrapper):
    """`step(state, action * scale)`: actions in [-1, 1] for a policy, the env's units inside."""

    def __init__(self, env: Any, scale: Float[np.ndarray, " A"]):
        super().__init__(env)
        self.scale = np.asarray(scale, np.float32)
        if self.scale.shape != (env.action_size,):
            raise ValueError(f"action scale: expected shape ({env.action_size},), got {self.scale.shape}")

    def step(self, state, action: Float[Array, "... A"]):
        return self.env.step(state, action * self.scale)


class AutoResetWrapper(Wrapper):
    """Done worlds start their next episode at the next step: `data`, `obs` and the env's `info` keys restored.

    `full_reset=False`: restored from the world's first state (cached in `info`, no reset compiled into the step).
    `full_reset=True`: restored from a fresh `reset` with a key carried in `info`, so each episode is a new draw.
    The keys the wrappers inside add (`steps`, `truncation`, `episode_done`, `episode_metrics`) are left to them.
    """

    def __init__(self, env: Any, full_reset: bool = False):
        super().__init__(env)
        self.full_reset = full_reset
        # the env's own info keys: what its `reset` returns, before any wrapper adds to it (traced, not compiled)
        self.env_keys = tuple(jax.eval_shape(env.unwrapped.reset, jax.random.PRNGKey(0)).info)

    def _episode(self, state) -> dict[str, Any]:
        return {"data": state.data, "obs": state.obs, "info": {k: state.info[k] for k in self.env_keys}}

    def reset(self, rng: Array):
        keys = jax.vmap(jax.random.split)(rng)  # [B, 2, 2]: the next resets' keys, this reset's
        state = self.env.reset(keys[:, 1])
        if self.full_reset:
            state.info[RNG] = keys[:, 0]
        else:
            state.info[FIRST] = self._episode(state)
        return state

    def step(self, state, action: Float[Array, "B A"]):
        info = dict(state.info)
        if "steps" in info:  # the episode wrapper counts from 0 again in worlds that were done
            info["steps"] = jnp.where(state.done, jnp.zeros_like(info["steps"]), info["steps"])
        state = self.env.step(state.replace(done=jnp.zeros_like(state.done), info=info), action)
        if self.full_reset:
            keys = jax.vmap(jax.random.split)(state.info[RNG])
            fresh = self._episode(self.env.reset(keys[:, 1]))
        else:
            fresh = state.info[FIRST]
        done = state.done

        def where_done(x, y):
            return jnp.where(done.reshape(done.shape + (1,) * (x.ndim - done.ndim)), x, y)

        restored = jax.tree.map(where_done, fresh, self._episode(state))
        info = {**state.info, **restored["info"]}
        if self.full_reset:
            info[RNG] = keys[:, 0]
        return state.replace(data=restored["data"], obs=restored["obs"], info=info)


def wrap_for_brax_training(
    env: Any,
    episode_length: int = 1000,
    action_repeat: int = 1,
    randomization_fn: Any = None,
    full_reset: bool = False,
) -> Wrapper:
    """brax's `VmapWrapper` and `EpisodeWrapper`, then `AutoResetWrapper`: the chain brax's trainers step.

    Pass as `wrap_env_fn` to `brax.training.agents.ppo.train` (with `functools.partial` for `full_reset`).
    """
    if randomization_fn is not None:
        raise ValueError(
            "randomization_fn: not supported; the env draws layouts, looks and lighting in reset (EnvConfig.variant)"
        )
    env = brax_training.VmapWrapper(env)
    env = brax_training.EpisodeWrapper(env, episode_length, action_repeat)
    return AutoResetWrapper(env, full_reset)
