"""Latent action model training speed: train steps/s and frames/s for a preset, on synthetic clips.

    python benchmarks/lam_train.py --preset small --steps 30 [--no-flow] [--out rows.jsonl]

The step is the `latent` stage's (same model, loss, optimiser, NSVQ bookkeeping, sharding over every local device);
the clips are random uint8 frames, so no videos artifact is needed. The flow term is forced on (kick-in at step 0)
unless --no-flow, since a real run spends most of its steps with it. Median of per-step times after warm-up,
`block_until_ready` on every step.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np
from flax import nnx

from vipra_jax import config as C
from vipra_jax.loaders.lam import build_lam
from vipra_jax.models.lpips import LPIPS
from vipra_jax.train import sharding
from vipra_jax.train.lam_objective import flow_config, loss_weights, lr_multipliers, make_loss_fn, make_post_update
from vipra_jax.train.optim import build_optimizer
from vipra_jax.train.state import init_state, make_train_step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--no-flow", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = C.preset(args.preset)
    overrides = {"latent.flow_kickin_step": 0, "latent.flow_warmup_steps": 1}
    if args.no_flow:
        overrides["latent.flow_weight"] = 0.0
    cfg = C.override(cfg, overrides)
    c = cfg.latent
    model = build_lam(cfg, 0)
    tx = build_optimizer(c.optim, nnx.state(model, nnx.Param), lr_multipliers(cfg))
    graphdef, state = init_state(model, tx, 0)
    lpips = LPIPS(c.lpips_net) if c.lpips_weight > 0 else None
    lp_g, lp_s = nnx.split(lpips) if lpips is not None else (None, None)
    step = make_train_step(
        graphdef,
        tx,
        make_loss_fn(loss_weights(cfg), flow_config(cfg), lp_g),
        make_post_update(c.discard_threshold, c.max_codebook_update_step),
    )
    mesh = sharding.make_mesh(fsdp=c.run.fsdp)
    sh = sharding.tree_shardings(state, mesh)
    state = jax.device_put(state, sh)
    jitted = jax.jit(step, out_shardings=(sh, None))
    size = cfg.data.image_size
    frames = np.random.default_rng(0).integers(0, 256, (c.run.batch_size, c.frames, size, size, 3), np.uint8)
    batch = sharding.shard_batch({"frames": frames}, mesh)
    t0 = time.perf_counter()
    state, m = jitted(state, batch, lp_s)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        state, m = jitted(state, batch, lp_s)
        jax.block_until_ready(m)
        if i >= args.warmup:
            times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    params = sum(x.size for x in jax.tree.leaves(state.params))
    row = {
        "bench": "lam_train",
        "preset": args.preset,
        "device": str(jax.devices()[0].device_kind),
        "devices": len(jax.devices()),
        "jax": jax.__version__,
        "params": int(params),
        "batch": c.run.batch_size,
        "frames": c.frames,
        "image_size": size,
        "flow": not args.no_flow,
        "compile_s": round(compile_s, 2),
        "step_ms": round(1000 * med, 2),
        "steps_per_s": round(1 / med, 2),
        "frames_per_s": round(c.run.batch_size * c.frames / med, 1),
        "loss": float(m["loss"]),
    }
    print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
