"""collect: record episodes in the MJX Bridge suite, as two artifacts of MCAP episodes.

- `videos` (actionless, for the latent action model and pretraining): the WidowX solving each task (scripted
  expert), a second embodiment (a floating two-finger hand) solving it, and the robot playing (random smooth motion).
- `demos` (with actions and proprio, for finetuning): scripted-expert demonstrations, tasks in turn:
  `collect.demo_episodes` for training, then `collect.val_demo_episodes` more for validation only (finetuning
  scores its held-out chunk MSE on them). `index.json` gives every demo's `split` ("train" or "val").

An episode whose MJX physics diverged (`BridgeEnv.step` holds and flags it) is left out. Videos lose it (more than
`MAX_DIVERGED` of them fail the stage); demos replace it with its split's next spare (`collect_plan.demo_spares`,
recorded only when needed), so each split keeps exactly its count and finetuning gets the demos it asks for.

All episodes use the randomised variant (the held-out variant is kept for evaluation). Usage:
    python -m stages.collect --preset tiny --seed 0
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from stages.runner import Payload, Stage
from stages.runner import main as runner_main
from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config, ConfigError
from vipra_jax.data import Episode, EpisodeMeta, encode_episode
from vipra_jax.data.collect_plan import (
    EMBODIMENTS,
    MAX_DIVERGED,
    EpisodePlan,
    batch_key,
    demo_spares,
    plan,
    stream_seed,
    world_keys,
)
from vipra_jax.envs import expert as expert_lib
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig
from vipra_jax.envs.native import NativeEnv
from vipra_jax.envs.rollout import NativeRollout, policy_rollout
from vipra_jax.envs.warp import WarpEnv

SCHEMA_VERSION = 2  # 2: frames stored as data.frame_format (png by default; 1 was always jpeg)
# demos: 2 added validation demos after the training ones, each index row with its split; 3: png frames
DEMOS_SCHEMA_VERSION = 3


@functools.cache
def _rollout_fn(image_size: int, num_envs: int, num_steps: int, noise: float, backend: str = "mjx", threads: int = 0):
    """One compiled batched rollout per shape (shared by the videos and demos builds of one process).

    `backend` "native": the same keys, layouts and policy with the physics in MuJoCo C (`envs/native.py`); "warp":
    the MJX rollout on MuJoCo Warp (`envs/warp.py`).
    """
    env = (WarpEnv if backend == "warp" else BridgeEnv)(EnvConfig(image_size=image_size))
    if backend == "native":
        return _native_rollout_fn(env, num_envs, num_steps, noise, threads)

    @jax.jit
    def rollout(key, task, embodiment, is_play):
        reset_keys, policy_keys = world_keys(key, num_envs)
        states = jax.vmap(lambda k, t, e: env.reset_to(k, t, T.RANDOM, 0, e))(reset_keys, task, embodiment)
        carry = jax.vmap(lambda k, p: expert_lib.collector_init(k, p, noise))(policy_keys, is_play)
        return policy_rollout(
            env, states, lambda s, c: expert_lib.collector_act(s, c, env.object_body, env.tcp_site), carry, num_steps
        )

    return rollout


def _native_rollout_fn(env: BridgeEnv, num_envs: int, num_steps: int, noise: float, threads: int):
    native = NativeEnv(env, num_envs, threads)
    run = NativeRollout(native, lambda s, c: expert_lib.collector_act(s, c, env.object_body, env.tcp_site))

    @jax.jit
    def prepare(key, task, embodiment, is_play):
        reset_keys, policy_keys = world_keys(key, num_envs)
        zeros = jnp.zeros(num_envs, jnp.int32)
        start, inputs = jax.vmap(native.initial)(reset_keys, task, zeros + T.RANDOM, zeros, embodiment)
        carry = jax.vmap(lambda k, p: expert_lib.collector_init(k, p, noise))(policy_keys, is_play)
        return start, inputs, carry

    def rollout(key, task, embodiment, is_play):
        start, inputs, carry = prepare(key, task, embodiment, is_play)
        return run(native.begin(start, inputs), carry, num_steps)

    return rollout


def record(cfg: Config, episodes: list[EpisodePlan], seed: int, with_actions: bool, desc: str, first: int = 0):
    """Run the plan in batches of `collect.num_envs`; yields (plan, Episode, diverged) in plan order.

    `first`: the plan index of `episodes[0]` (a multiple of `collect.num_envs`: the demos' spares start at one).
    `diverged`: the MJX physics of that world went non-finite and was held (`BridgeEnv.step`); its recording is not
    a physical episode.
    """
    c, d = cfg.collect, cfg.data
    rollout = _rollout_fn(d.image_size, c.num_envs, c.max_steps, c.noise, cfg.physics.backend, cfg.physics.threads)
    for start in tqdm(range(0, len(episodes), c.num_envs), desc=desc, unit="batch", disable=None):
        chunk = episodes[start : start + c.num_envs]
        padded = chunk + [chunk[-1]] * (c.num_envs - len(chunk))  # fixed shapes: one compile
        traj = rollout(
            batch_key(seed, first + start),
            jnp.array([p.task for p in padded], jnp.int32),
            jnp.array([p.embodiment for p in padded], jnp.int32),
            jnp.array([p.play for p in padded]),
        )
        images, actions = np.asarray(traj.image), np.asarray(traj.action)
        proprio, success = np.asarray(traj.proprio), np.asarray(traj.final.reward)
        diverged = np.asarray(traj.final.info["diverged"])
        for i, p in enumerate(chunk):
            spec = T.TASKS[p.task]
            meta = EpisodeMeta(
                task="play" if p.play else spec.name,
                instruction="" if p.play else spec.instruction,
                embodiment=EMBODIMENTS[p.embodiment],
                fps=d.fps,
                seed=seed,
                success=bool(success[i] > 0) and not p.play,
                camera=d.camera,
            )
            yield (
                p,
                Episode(
                    frames=images[i],
                    actions=actions[i] if with_actions else None,
                    proprio=proprio[i] if with_actions else None,
                    meta=meta,
                ),
                bool(diverged[i]),
            )


def _run(kind: str, cfg: Config, inputs: Mapping[str, Artifact], seed: int) -> Payload:
    del inputs
    if cfg.data.fps != 5.0:
        raise ConfigError(f"data.fps: the Bridge suite controls at 5 Hz, got {cfg.data.fps}")
    if cfg.physics.threads < 0:
        raise ConfigError(f"physics.threads: expected >= 0 (0: every CPU core), got {cfg.physics.threads}")
    episodes = plan(cfg, kind)
    if not episodes:
        raise ConfigError(f"collect: the plan for {kind} is empty; raise its episode counts")
    files, index = {}, []
    per_task: dict[str, list[bool]] = {}
    stream = stream_seed(seed, kind)
    dropped = []
    # demos: each split keeps exactly its count; a diverged demo is replaced by its split's next spare
    wanted = {"train": cfg.collect.demo_episodes, "val": cfg.collect.val_demo_episodes}
    kept = dict.fromkeys(wanted, 0)

    def keep(n: int, p: EpisodePlan, ep: Episode) -> None:
        kept[p.split] += 1
        name = f"episodes/{kind}_{len(index):06d}.mcap"
        files[name] = encode_episode(ep, frame_format=cfg.data.frame_format, jpeg_quality=cfg.data.jpeg_quality)
        index.append(
            {
                "file": name,
                "plan_index": n,  # where its reset key comes from (`evals.replay_demos`); dropped ones leave gaps
                "task": ep.meta.task,
                "embodiment": ep.meta.embodiment,
                "steps": ep.num_steps,
                "success": ep.meta.success,
                **({"split": p.split} if kind == "demos" else {}),
            }
        )
        if not p.play:
            per_task.setdefault(f"{ep.meta.embodiment}/{ep.meta.task}", []).append(ep.meta.success)

    for n, (p, ep, diverged) in enumerate(record(cfg, episodes, stream, kind == "demos", f"collect {kind}")):
        if diverged:
            dropped.append(f"{n} ({ep.meta.task})")
        else:
            keep(n, p, ep)
    if kind == "demos" and dropped:
        first, spares = demo_spares(cfg)
        for j, (p, ep, diverged) in enumerate(record(cfg, spares, stream, True, "collect demo spares", first)):
            if diverged:
                dropped.append(f"{first + j} ({ep.meta.task}, a spare)")
            elif kept[p.split] < wanted[p.split]:
                keep(first + j, p, ep)
        short = {s: wanted[s] - kept[s] for s in wanted if kept[s] < wanted[s]}
        if short:
            raise RuntimeError(
                f"collect demos: the physics diverged in {len(dropped)} episodes, more than the "
                f"{len(spares)} spares ({MAX_DIVERGED:.0%} of each split) replace, {short} demos short: the "
                "simulation is unstable at these settings (physics.*), not a rare contact"
            )
    if dropped:
        print(
            f"warning: collect {kind}: dropped {len(dropped)} episode(s) whose physics diverged: "
            f"plan index {', '.join(dropped)}" + (" (replaced by spares)" if kind == "demos" else ""),
            file=sys.stderr,
        )
    if kind == "videos" and len(dropped) > MAX_DIVERGED * len(episodes):
        raise RuntimeError(
            f"collect {kind}: the physics diverged in {len(dropped)} of {len(episodes)} episodes (more than "
            f"{MAX_DIVERGED:.0%}): the simulation is unstable at these settings (physics.*), not a rare contact"
        )
    files["index.json"] = json.dumps(index, indent=1).encode()
    metrics = {"episodes": len(index), "diverged": len(dropped), "steps": sum(e["steps"] for e in index)}
    if kind == "demos":
        metrics["val_episodes"] = sum(row["split"] == "val" for row in index)
    metrics.update({f"success/{k}": float(np.mean(v)) for k, v in sorted(per_task.items())})
    return Payload(files=files, metrics=metrics)


def run_videos(cfg: Config, inputs: Mapping[str, Artifact], seed: int) -> Payload:
    return _run("videos", cfg, inputs, seed)


def run_demos(cfg: Config, inputs: Mapping[str, Artifact], seed: int) -> Payload:
    return _run("demos", cfg, inputs, seed)


VIDEOS = Stage(
    "videos",
    SCHEMA_VERSION,
    ("data", "collect", "physics"),
    {},
    run_videos,
    "Actionless videos: robot and floating-hand embodiments solving tasks, robot play.",
)
DEMOS = Stage(
    "demos",
    DEMOS_SCHEMA_VERSION,
    ("data", "collect", "physics"),
    {},
    run_demos,
    "Scripted-expert demonstrations with 7-D actions and proprio (training, then validation demos).",
)


def main(argv=None) -> int:
    return runner_main([VIDEOS, DEMOS], argv, prog="python -m stages.collect")


if __name__ == "__main__":
    raise SystemExit(main())
