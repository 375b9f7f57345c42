"""State-based PPO on one Bridge task's dense reach-and-grasp reward, trained by `brax.training.agents.ppo`.

The env is `BridgeEnv` with `reward="reach_grasp"` and `state_obs=True` (no pixels), its actions scaled from [-1, 1]
(`ScaledActions`); brax's `ppo.train` drives it through `wrap_for_brax_training` (docs/env_contract.md). Roll and
pitch are frozen by default (`rotate`), so the policy moves the TCP, turns it about z and opens or closes the
gripper, pointing down as every Bridge grasp does.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo_train

from vipra_jax.envs import tasks as T
from vipra_jax.envs.brax_wrappers import ScaledActions, action_scale, wrap_for_brax_training
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig


@dataclass(frozen=True)
class PPOConfig:
    task: str = "stack_cube"
    variant: str = "random"
    rotate: tuple[bool, bool, bool] = (False, False, True)  # roll, pitch, yaw under the policy's control
    # 5M env steps: 11 minutes on one H200, compile included (18k env steps/s at 2048 worlds once warm, RESULTS.md)
    num_timesteps: int = 5_000_000
    num_envs: int = 2048
    episode_length: int = 40  # control steps (8 s at 5 Hz); below every task's own limit
    full_reset: bool = True  # each episode a new layout (else each world replays its first)
    unroll_length: int = 10
    batch_size: int = 512
    num_minibatches: int = 16
    num_updates_per_batch: int = 4
    learning_rate: float = 3e-4
    entropy_cost: float = 1e-2
    discounting: float = 0.97
    reward_scaling: float = 1.0
    hidden: tuple[int, ...] = (256, 256)
    num_evals: int = 10
    num_eval_envs: int = 128
    run_evals: bool = True
    # Episode sums of the training rollouts, reported every `training_metrics_steps` env steps (brax's logger):
    # a reward curve without the evaluator's rollouts.
    log_training_metrics: bool = False
    training_metrics_steps: int | None = None
    seed: int = 0

    def __post_init__(self):
        if self.task not in T.TASK_INDEX:
            raise ValueError(f"ppo.task: expected one of {list(T.TASK_INDEX)}, got {self.task!r}")
        if self.num_envs < 1 or (self.batch_size * self.num_minibatches) % self.num_envs:
            raise ValueError(
                f"ppo.num_envs: {self.num_envs} must divide batch_size * num_minibatches "
                f"({self.batch_size} * {self.num_minibatches})"
            )
        if not 1 <= self.episode_length <= T.TASKS[T.TASK_INDEX[self.task]].max_steps:
            raise ValueError(f"ppo.episode_length: expected 1..{self.task}'s max steps, got {self.episode_length}")


def _device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
    """`x` stacked along a new leading axis, one slice per device: what pmap-ed code such as brax's takes."""
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("d",)), jax.sharding.PartitionSpec("d"))
    return jax.tree.map(lambda y: jax.device_put(jnp.stack([y] * len(devices)), sharding), x)


def _restore_device_put_replicated() -> None:
    """brax 0.14.2's trainers call `jax.device_put_replicated`, gone from JAX's namespace since 0.10.0 (brax issue
    671; docs/env_contract.md): put JAX's documented drop-in replacement there, once, when it is missing."""
    try:
        jax.device_put_replicated  # noqa: B018
    except AttributeError:
        jax.device_put_replicated = _device_put_replicated


def make_env(cfg: PPOConfig) -> ScaledActions:
    """The one-task scene with state observations and the dense reward, actions in [-1, 1]."""
    env_cfg = EnvConfig(render=False, tasks=(cfg.task,), variant=cfg.variant, reward="reach_grasp", state_obs=True)
    return ScaledActions(BridgeEnv(env_cfg), action_scale(env_cfg.limits, cfg.rotate))


def train(
    cfg: PPOConfig, progress: Callable[[int, dict[str, Any]], None] = lambda step, metrics: None
) -> tuple[Callable, Any, dict[str, Any]]:
    """brax's `(make_policy, params, metrics)`; `progress(env_steps, metrics)` after each evaluation."""
    _restore_device_put_replicated()
    networks = functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=cfg.hidden,
        value_hidden_layer_sizes=cfg.hidden,
        policy_obs_key="state",
        value_obs_key="state",
    )
    return ppo_train.train(
        environment=make_env(cfg),
        num_timesteps=cfg.num_timesteps,
        wrap_env_fn=functools.partial(wrap_for_brax_training, full_reset=cfg.full_reset),
        num_envs=cfg.num_envs,
        episode_length=cfg.episode_length,
        unroll_length=cfg.unroll_length,
        batch_size=cfg.batch_size,
        num_minibatches=cfg.num_minibatches,
        num_updates_per_batch=cfg.num_updates_per_batch,
        learning_rate=cfg.learning_rate,
        entropy_cost=cfg.entropy_cost,
        discounting=cfg.discounting,
        reward_scaling=cfg.reward_scaling,
        normalize_observations=True,
        network_factory=networks,
        num_evals=cfg.num_evals,
        # brax builds its Evaluator, and compiles the eval env's reset for `num_eval_envs` worlds, even with evaluations
        # off; over zero worlds XLA folds that program away (~3 s to compile instead of ~16 s on a 2-core CPU)
        num_eval_envs=cfg.num_eval_envs if cfg.run_evals else 0,
        run_evals=cfg.run_evals,
        log_training_metrics=cfg.log_training_metrics,
        training_metrics_steps=cfg.training_metrics_steps,
        seed=cfg.seed,
        progress_fn=progress,
    )
