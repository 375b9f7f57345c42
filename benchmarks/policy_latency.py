"""Policy latency: ms per 14-action chunk (flow matching, 10 Euler steps) with and without the prefix KV cache.

    python benchmarks/policy_latency.py --config small --batch 1 1024 [--out rows.jsonl]
    python benchmarks/policy_latency.py --config 7b --batch 1 --repeats 100

The timed function is the FM policy's sampler (`FlowMatchingHead.sample_actions`: prefix once, then 10 suffix passes
of 14 action tokens against its cache) or the uncached reference (`integrate_uncached`: the whole sequence every
step), on random token inputs of the preset's layout (text + frames t-1, t) and random weights cast to
`--param-dtype`.
Jitted with the weights as an argument; `block_until_ready`; median of `--repeats` calls after warm-up.

    python benchmarks/policy_latency.py --config small --act --batch 1 [--repeats 200] [--set KEY=VALUE ...]

`--act` times the whole runtime `Policy` instead (pixels and an instruction in, un-normalised actions out, the
VQ tokenizer included; random weights of the preset's shapes, BPE text, as `serve_latency.py` builds it) and splits
a call into what the host adds and what the device computes, interleaving per repeat: `Policy.act` end to end; the
same compiled chunk on inputs already on the device, its result copied back (`jitted_ms`, the floor: compute plus
the least dispatch);
their paired difference (`host_ms`); the tokenizer alone on the two frames; and the parts the host may do per call:
`jax.random.PRNGKey` for an int seed, text rows to the device, frames to the device with `jnp.asarray`, flattening
the nnx weight state, and a jitted call that computes nothing over the weight state, over the flat weights and over
the flat weights with the inputs as numpy arrays. The parts run on the code imported, so run it at two commits for
a before/after. With several `--batch` sizes a last row names the sizes that pay for a server's `--batch-sizes`
(`pay`: a smaller compiled size only where its call is over 10 % faster than padding up to the next one).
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


def act_breakdown(config: str, b: int, repeats: int, overrides: dict[str, str]) -> dict:
    """`--act`: `Policy.act` at batch `b` against its compiled chunk on device inputs, and the host parts (ms)."""
    from serve_latency import INSTRUCTIONS, random_policy  # noqa: PLC0415

    policy = random_policy(config, overrides)
    s = policy.image_size
    frames = np.random.default_rng(0).integers(0, 256, (b, 2, s, s, 3), dtype=np.uint8)
    prompts = [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(b)]
    weights = policy.weights
    leaves, treedef = jax.tree.flatten(weights)
    floor = jax.jit(lambda w, obs, k: policy.chunk(jax.tree.unflatten(treedef, w), obs, k))
    key = jax.random.PRNGKey(3)
    text = jax.tree.map(jnp.asarray, policy.text_rows(prompts))
    dev_obs = Observation(text, images=jnp.asarray(frames))
    host_obs = Observation(policy.text_rows(prompts), images=frames)
    tok_graph, tok_state = policy._tokenizer  # the policy's VQ tokenizer, split at load
    tokenize = jax.jit(
        lambda st, im: nnx.merge(tok_graph, st).tokenize(im.reshape(-1, *im.shape[2:]).astype(jnp.float32) / 255.0)
    )
    nothing = jax.jit(lambda *a: 0)

    def timed(fn) -> float:
        jax.block_until_ready(fn())
        jax.block_until_ready(fn())
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        return time.perf_counter() - t0

    act = lambda: policy.act(frames, prompts, seed=3)  # noqa: E731
    on_device = lambda: np.asarray(floor(leaves, dev_obs, key))  # noqa: E731 (the chunk comes back to the host)
    np.testing.assert_allclose(act(), on_device(), atol=1e-5)  # the same chunk
    pairs = [(timed(act), timed(on_device)) for _ in range(repeats)]
    a, d = (np.array(x) * 1e3 for x in zip(*pairs, strict=True))
    med = lambda fn: 1e3 * time_fn(fn, (), repeats)[0]  # noqa: E731
    return {
        "benchmark": "policy_act",
        "config": config,
        "device": jax.devices()[0].device_kind,
        "batch": b,
        "image_size": s,
        "overrides": overrides,
        "weight_arrays": len(leaves),
        "act_ms": float(np.median(a)),
        "jitted_ms": float(np.median(d)),
        "host_ms": float(np.median(a - d)),
        "tokenizer_ms": med(lambda: tokenize(tok_state, dev_obs.images)),
        "prng_key_ms": med(lambda: jax.random.PRNGKey(3)),
        "text_rows_to_device_ms": med(lambda: jax.tree.map(jnp.asarray, policy.text_rows(prompts))),
        "frames_asarray_ms": med(lambda: jnp.asarray(frames)),
        "flatten_weight_state_ms": med(lambda: jax.tree.flatten(weights)),
        "dispatch_weight_state_ms": med(lambda: nothing(weights, dev_obs, key)),
        "dispatch_flat_weights_ms": med(lambda: nothing(leaves, dev_obs, key)),
        "dispatch_flat_weights_numpy_inputs_ms": med(lambda: nothing(leaves, host_obs, np.asarray(key))),
        "repeats": repeats,
    }


def pay(ms_by_batch: dict[int, float], saving: float = 0.1) -> list[int]:
    """The batch sizes worth compiling for a server: the largest, and each smaller one whose call is more than
    `saving` faster than the next larger kept one's (else padding up to that one costs less than `saving`)."""
    kept = [max(ms_by_batch)]
    for b in sorted(ms_by_batch, reverse=True)[1:]:
        if ms_by_batch[b] < (1 - saving) * ms_by_batch[kept[-1]]:
            kept.append(b)
    return sorted(kept)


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
    ap.add_argument("--act", action="store_true", help="time the runtime Policy (pixels in) and its host parts")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="--act: config overrides")
    args = ap.parse_args()
    if args.act:
        overrides = dict(kv.split("=", 1) for kv in args.set)
        rows = [act_breakdown(args.config, b, args.repeats, overrides) for b in args.batch]
        for row in rows:
            emit(row, args.out)
        if len(rows) > 1:
            ms = {r["batch"]: r["act_ms"] for r in rows}
            emit({"benchmark": "policy_act_batch_sizes", "config": args.config, "act_ms": ms, "pay": pay(ms)}, args.out)
        return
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
