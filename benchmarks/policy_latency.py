"""Policy latency: ms per 14-action chunk (flow matching, 10 Euler steps) with and without the prefix KV cache.

    python benchmarks/policy_latency.py --config small --batch 1 1024 [--out rows.jsonl]
    python benchmarks/policy_latency.py --config 7b --batch 1 --repeats 100

The timed function is the FM policy's sampler (`FlowMatchingHead.sample_actions`: prefix once, then 10 suffix passes
of 14 action tokens against its cache) or the uncached reference (`integrate_uncached`: the whole sequence every
step), on random token inputs of the preset's layout (text + frames t-1, t) and random weights cast to
`--param-dtype`.
Jitted with the weights as an argument; `block_until_ready`; median of `--repeats` calls after warm-up.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from pretrain_mfu import CONFIGS  # benchmarks/ is on sys.path when run as a script
from rows import emit  # benchmarks/ is on sys.path when run as a script

from vipra_jax import config as C
from vipra_jax.loaders.policy import action_shape, head_from_config, inference_flow
from vipra_jax.loaders.video_model import transformer_shape
from vipra_jax.models.batch import Observation
from vipra_jax.models.video_model import VideoModelShape
from vipra_jax.presets import PRESETS


def build(config: str, dtype: str, image_tokens: int | None, text_len: int | None, attention: str | None = None):
    cfg = C.preset(config if config in PRESETS else "paper")
    t = transformer_shape(cfg)
    if config in CONFIGS:
        t = dataclasses.replace(t, **CONFIGS[config])
    t = dataclasses.replace(t, dtype=dtype, remat="none", attention=attention or t.attention)
    grid = cfg.data.image_size // cfg.tokenizer.model.downsample
    shape = VideoModelShape(
        transformer=t,
        text_encoder="minilm",
        text_vocab=0,
        text_len=text_len or cfg.pretrain.model.text_len,
        image_codes=int(np.prod(cfg.tokenizer.model.levels)),
        image_tokens=image_tokens or grid * grid,
        latent_codes=cfg.latent.model.codebook_size,
        codes_per_transition=cfg.latent.model.code_grid**2,
        latent_chunk=cfg.pretrain.model.latent_chunk,
    )
    return cfg, shape


def inputs(shape: VideoModelShape, b: int) -> Observation:
    r = np.random.default_rng(0)
    return Observation.from_dict(
        {
            "text_features": jnp.asarray(r.normal(size=(b, shape.text_len, 384)).astype(np.float32)),
            "text_valid": jnp.ones((b, shape.text_len), bool),
            "frames": jnp.asarray(r.integers(0, shape.image_codes, (b, 2, shape.image_tokens)), jnp.int32),
        }
    )


def samplers(cfg: C.Config, shape: VideoModelShape, param_dtype: str, unroll_euler: bool):
    """(weights cast to `param_dtype`, jitted cached sampler, jitted uncached reference, parameter count, action
    shape): `fn(weights, obs, key)` -> a chunk of actions."""
    cfg = C.override(cfg, {"finetune.model.head": "fm"})  # the timed sampler is the flow-matching one
    action = action_shape(cfg)
    model = head_from_config(cfg, shape, 0)
    # the eval's Euler steps (0: the policy's own, `finetune.val_flow_steps`), as `load_policy` would sample
    model.flow = inference_flow(model.flow, cfg.eval.flow_steps, cfg.eval.noise)
    model.flow = dataclasses.replace(model.flow, unroll=unroll_euler)
    graphdef, state = nnx.split(model)
    del model
    state = jax.tree.map(
        lambda x: x.astype(jnp.dtype(param_dtype)) if jnp.issubdtype(x.dtype, jnp.floating) else x, state
    )
    n_params = int(sum(x.size for x in jax.tree.leaves(state)))

    @jax.jit
    def cached(st, obs, key):
        return nnx.merge(graphdef, st).sample_actions(key, obs)

    @jax.jit
    def uncached(st, obs, key):
        noise = jax.random.normal(key, (obs.batch_size, action.horizon, action.action_dim))
        return nnx.merge(graphdef, st).integrate_uncached(obs, noise)

    return state, cached, uncached, n_params, action


def time_fn(fn, args, repeats: int, warmup: int = 3) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), compile_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="small", help="a preset or one of " + ", ".join(CONFIGS))
    ap.add_argument("--batch", type=int, nargs="+", default=[1])
    ap.add_argument("--dtype", choices=["float32", "bfloat16"], default="bfloat16", help="compute dtype")
    ap.add_argument("--param-dtype", choices=["float32", "bfloat16"], default="bfloat16")
    ap.add_argument("--attention", choices=["xla", "cudnn"], default=None, help="default: the preset's")
    ap.add_argument("--image-tokens", type=int, default=None)
    ap.add_argument("--text-len", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--no-uncached", action="store_true", help="skip the uncached reference")
    ap.add_argument("--unroll-euler", action="store_true", help="the Euler loop unrolled (FlowMatching.unroll)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg, shape = build(args.config, args.dtype, args.image_tokens, args.text_len, args.attention)
    state, cached, uncached, n_params, action = samplers(cfg, shape, args.param_dtype, args.unroll_euler)
    steps = cfg.eval.flow_steps or cfg.finetune.val_flow_steps

    prefix_len = shape.text_len + 2 * (shape.image_tokens + 1)
    for b in args.batch:
        batch = inputs(shape, b)
        key = jax.random.PRNGKey(0)
        for name, fn in (("cached", cached), ("uncached", uncached)):
            if name == "uncached" and args.no_uncached:
                continue
            dt, compile_s = time_fn(fn, (state, batch, key), args.repeats)
            row = {
                "config": args.config,
                "device": jax.devices()[0].device_kind,
                "params": n_params,
                "dtype": args.dtype,
                "param_dtype": args.param_dtype,
                "attention": shape.transformer.attention,
                "prefix_tokens": prefix_len,
                "action_tokens": action.horizon,
                "euler_steps": steps,
                "euler_unrolled": args.unroll_euler,
                "xla_flags": os.environ.get("XLA_FLAGS", ""),
                "batch": b,
                "kv_cache": name == "cached",
                "ms_per_chunk_call": dt * 1e3,
                "chunks_per_s": b / dt,
                "compile_s": compile_s,
                "repeats": args.repeats,
            }
            emit(row, args.out)


if __name__ == "__main__":
    main()
