"""What the collect stage records, and with which keys: the episode plan of each kind (`videos`, `demos`) and the
per-batch and per-world PRNG keys, a pure function of (stage seed, kind, plan index).

`stages.collect` records from these, and `evals.replay_demos` rebuilds a demo's reset from them, so the episode can
be replayed as it was recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
from jaxtyping import Array

from vipra_jax.config import Config, ConfigError
from vipra_jax.envs import tasks as T

EMBODIMENTS = ("widowx250s", "floating_hand")
# Episodes whose MJX physics went non-finite are dropped (a rare contact blow-up on a GPU); more than this fraction
# means the physics settings are unstable and the stage fails instead. Demos get this many spares per split.
MAX_DIVERGED = 0.02


@dataclass(frozen=True)
class EpisodePlan:
    task: int
    embodiment: int
    play: bool
    split: str = "train"  # demos: "train" or "val" (validation only, never trained on)


def plan(cfg: Config, kind: str) -> list[EpisodePlan]:
    c = cfg.collect
    unknown = [t for t in c.tasks if t not in T.TASK_INDEX]
    if unknown or not c.tasks:
        raise ConfigError(f"collect.tasks: unknown task(s) {unknown}; expected some of {list(T.TASK_INDEX)}")
    tasks = [T.TASK_INDEX[t] for t in c.tasks]
    if kind == "demos":
        # validation demos come last, so the training demos are the same whatever their number
        return [EpisodePlan(tasks[i % len(tasks)], 0, False) for i in range(c.demo_episodes)] + [
            EpisodePlan(tasks[i % len(tasks)], 0, False, "val") for i in range(c.val_demo_episodes)
        ]
    return (
        [EpisodePlan(t, 0, False) for t in tasks for _ in range(c.video_episodes_per_task)]
        + [EpisodePlan(t, 1, False) for t in tasks for _ in range(c.hand_episodes_per_task)]
        + [EpisodePlan(tasks[i % len(tasks)], 0, True) for i in range(c.play_episodes)]
    )


def demo_spares(cfg: Config) -> tuple[int, list[EpisodePlan]]:
    """The demos recorded only to stand in for diverged ones: (the first one's plan index, their plans).

    Each split gets ceil(MAX_DIVERGED x its count) spares, its tasks continuing in turn. They start at the first
    batch after the plan's last (`collect.num_envs` worlds a batch), so `batch_key` / `world_keys` key them as any
    other batch, and the plan itself stays what it is whether or not they are ever recorded.
    """
    c = cfg.collect
    tasks = [T.TASK_INDEX[t] for t in c.tasks]
    planned = c.demo_episodes + c.val_demo_episodes
    first = -(-planned // c.num_envs) * c.num_envs
    out = []
    for split, count in (("train", c.demo_episodes), ("val", c.val_demo_episodes)):
        spare = math.ceil(MAX_DIVERGED * count) if count else 0
        out += [EpisodePlan(tasks[(count + i) % len(tasks)], 0, False, split) for i in range(spare)]
    return first, out


def demo_plan_at(cfg: Config) -> dict[int, EpisodePlan]:
    """Every plan index a demo can have, the spares' included, and its plan."""
    first, spares = demo_spares(cfg)
    return {**dict(enumerate(plan(cfg, "demos"))), **{first + j: p for j, p in enumerate(spares)}}


def stream_seed(seed: int, kind: str) -> int:
    """The seed of a kind's episode stream: videos and demos draw different episodes from the same stage seed."""
    return seed * 2 + (kind == "demos")


def batch_key(stream: int, start: int) -> Array:
    """The key of the batch whose first episode is plan index `start` (`record` runs `collect.num_envs` at a time)."""
    return jax.random.fold_in(jax.random.PRNGKey(stream), start)


def world_keys(key: Array, num_envs: int) -> tuple[Array, Array]:
    """A batch key's per-world (reset, expert) keys; world i of the batch is plan index `start + i`.

    `evals.replay_demos` rebuilds a demo's reset from these, so the episode can be replayed as it was recorded.
    """
    k_reset, k_policy = jax.random.split(key)
    return jax.random.split(k_reset, num_envs), jax.random.split(k_policy, num_envs)
