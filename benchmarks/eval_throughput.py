"""Closed-loop evaluation throughput vs parallel episodes, policy included, split into physics / rendering / policy.

    python benchmarks/eval_throughput.py --envs 64 256 1024 4096 --config small [--out rows.jsonl]

For each number of parallel episodes, three loops over the same grid episodes (one 60-step segment each, timed
after a compile call, `block_until_ready`), all through `evals.closed_loop.ClosedLoop`:
  physics  no pixels, the no-op policy            -> physics + metrics
  render   pixels, the no-op policy               -> + rendering
  policy   pixels, a random-init ViPRA-FM policy  -> + tokenizer, prefix, 10 Euler steps every `--execute` steps
of the preset's shapes (BPE text; weights are random, so the timing, not the behaviour, is what counts). Rows give
control steps/s (episodes x steps / s), episodes/min at SIMPLER's horizons (three tasks of 60 steps, one of 120),
and the split, and the time 4 tasks x 240 episodes would take at that throughput.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from rows import emit  # benchmarks/ is on sys.path when run as a script

from evals.closed_loop import ClosedLoop, PolicyAdapter, hold_still, plan_episodes
from vipra_jax import config as C
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig
from vipra_jax.loaders.policy import head_from_config
from vipra_jax.loaders.tokenizer import tokenizer_shape
from vipra_jax.loaders.video_model import video_shape
from vipra_jax.models.action_norm import ActionStats
from vipra_jax.models.text import BPETokenizer
from vipra_jax.models.vq_tokenizer import VQTokenizer
from vipra_jax.policy.policy import Policy, TextRows
from vipra_jax.presets import PRESETS

STEPS = 60


def random_policy(cfg: C.Config) -> Policy:
    instructions = [t.instruction for t in T.TASKS]
    bpe = BPETokenizer.train(instructions, cfg.pretrain.model.bpe_vocab)
    cfg = C.override(cfg, {"pretrain.model.text_encoder": "bpe", "finetune.model.head": "fm"})
    tshape = tokenizer_shape(cfg)
    shape = video_shape(
        cfg,
        bpe.vocab_size,
        int(np.prod(tshape.levels)),
        (tshape.image_size // tshape.downsample) ** 2,
        cfg.latent.model.codebook_size,
        cfg.latent.model.code_grid**2,
    )
    model = head_from_config(cfg, shape, 0)
    tok = VQTokenizer(tshape, rngs=nnx.Rngs(1))
    stats = ActionStats((0.0,) * 6 + (0.0,), (0.01,) * 6 + (1.0,))
    return Policy(model, tok, stats, TextRows("bpe", shape.text_len, bpe))


def time_loop(env, policy, n: int, execute: int, repeats: int) -> tuple[float, float]:
    specs = plan_episodes([t.name for t in T.TASKS], ["grid"], episodes=max(1, n // 4), repeats=1)[:n]
    specs = (specs * (n // len(specs) + 1))[:n]
    cl = ClosedLoop(env, policy, STEPS, record=0)
    keys = jnp.stack([s.key(0) for s in specs])
    i32 = lambda xs: jnp.asarray(np.array(xs, np.int32))  # noqa: E731
    text = jax.tree.map(jnp.asarray, policy.text([T.TASKS[s.task].instruction for s in specs]))
    state = cl.reset(
        keys, i32([s.task for s in specs]), i32([s.variant for s in specs]), i32([s.episode for s in specs]), text
    )
    weights, ex = policy.weights(), jnp.int32(execute)
    t0 = time.perf_counter()
    jax.block_until_ready(cl.segment(weights, state, ex))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(cl.segment(weights, state, ex))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), compile_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, nargs="+", default=[64, 256, 1024])
    ap.add_argument("--config", default="small", choices=sorted(PRESETS))
    ap.add_argument("--execute", type=int, default=7)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = C.preset(args.config)
    size = cfg.data.image_size
    envs = {False: BridgeEnv(EnvConfig(image_size=size, render=False)), True: BridgeEnv(EnvConfig(image_size=size))}
    vipra = PolicyAdapter(random_policy(cfg))
    for n in args.envs:
        t_phys, c_phys = time_loop(envs[False], hold_still(14), n, args.execute, args.repeats)
        t_rend, c_rend = time_loop(envs[True], hold_still(14), n, args.execute, args.repeats)
        t_full, c_full = time_loop(envs[True], vipra, n, args.execute, args.repeats)
        per_step = t_full / STEPS
        mean_h = float(np.mean(T.TASK_MAX_STEPS))  # an episode of each task: 60, 60, 60, 120
        row = {
            "device": jax.devices()[0].device_kind,
            "config": args.config,
            "envs": n,
            "execute": args.execute,
            "control_steps_per_s": n * STEPS / t_full,
            "episodes_per_min": 60.0 * n / (per_step * mean_h),
            "physics_s": t_phys,
            "render_s": t_rend - t_phys,
            "policy_s": t_full - t_rend,
            "segment_s": t_full,
            "compile_s": c_phys + c_rend + c_full,
            # 4 tasks x 240 episodes = 240 x (3 x 60 + 120) control steps at this throughput
            "projected_4x240_s": 240 * int(np.sum(T.TASK_MAX_STEPS)) / (n * STEPS / t_full),
        }
        emit(row, args.out)


if __name__ == "__main__":
    main()
