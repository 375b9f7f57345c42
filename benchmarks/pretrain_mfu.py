"""Pretraining throughput: tokens/s, model FLOP utilisation (MFU) and peak memory of the `pretrain` train step.

    python benchmarks/pretrain_mfu.py --config small --batch 64 [--remat none] [--out rows.jsonl]
    python benchmarks/pretrain_mfu.py --config 1b --batch 16 --image-tokens 256 --remat full

The step is the `pretrain` stage's (VideoModel, 0.48/0.48/0.02 loss, AdamW, sharding over every local device) on
random token batches of the stage's layout. Model FLOPs per step = 6 x (decoder + head parameters used) x tokens
+ causal attention scores (`TransformerShape.flops_per_token`); MFU = model FLOPs / step time / peak, peak = dense
bf16 989 TFLOP/s for H100/H200 SXM (`--peak` to override). Median of per-step times after warm-up,
`block_until_ready` on every step.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import jax
import numpy as np
from flax import nnx
from rows import emit  # benchmarks/ is on sys.path when run as a script

from vipra_jax import config as C
from vipra_jax.loaders.video_model import transformer_shape
from vipra_jax.models.batch import TokenBatch
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_model import VideoModel, VideoModelShape
from vipra_jax.presets import PRESETS
from vipra_jax.train import sharding
from vipra_jax.train.optim import build_optimizer
from vipra_jax.train.pretrain_objective import PretrainWeights, make_loss_fn
from vipra_jax.train.state import init_state, make_train_step

PEAK_BF16 = {"H100": 989e12, "H200": 989e12, "A100": 312e12}
CONFIGS = {  # decoder shapes beyond the presets
    "1b": dict(width=2048, depth=20, heads=16, kv_heads=16, mlp_dim=5632),
    "7b": dict(width=4096, depth=32, heads=32, kv_heads=32, mlp_dim=11008),
}


def model_flops_per_step(shape: VideoModelShape, batch: int) -> float:
    t = shape.seq_len
    dec = shape.transformer.flops_per_token(t) * t
    d = shape.transformer.width
    heads = 2 * shape.image_tokens * shape.image_vocab  # frame (logged) + future frame
    heads += shape.latent_chunk * shape.codes_per_transition * shape.latent_vocab
    heads += (shape.text_len - 1) * shape.text_vocab
    return batch * (dec + 6.0 * d * heads)


def random_batch(shape: VideoModelShape, batch: int, seed: int = 0) -> TokenBatch:
    r = np.random.default_rng(seed)
    return TokenBatch.from_dict(
        {
            "text_ids": r.integers(3, shape.text_vocab, (batch, shape.text_len), dtype=np.int32),
            "text_valid": np.ones((batch, shape.text_len), bool),
            "frames": r.integers(0, shape.image_codes, (batch, 2, shape.image_tokens), dtype=np.int32),
            "future": r.integers(0, shape.image_codes, (batch, shape.image_tokens), dtype=np.int32),
            "latents": r.integers(
                0, shape.latent_codes, (batch, shape.latent_chunk, shape.codes_per_transition), dtype=np.int32
            ),
        }
    )


def peak_flops(override: float | None) -> float:
    if override:
        return override
    kind = jax.devices()[0].device_kind
    for name, peak in PEAK_BF16.items():
        if name in kind:
            return peak
    return float("nan")


def pretrain_shape(
    config: str,
    *,
    dtype: str = "bfloat16",
    remat: str | None = None,
    scan_layers: bool = True,
    image_tokens: int | None = None,
    image_codes: int = 512,
    text_len: int | None = None,
    attention: str | None = None,
) -> tuple[C.Config, VideoModelShape]:
    """The preset's (or a `CONFIGS` shape's) video model with a BPE text head over random-token vocabularies."""
    cfg = C.preset(config if config in PRESETS else "small")
    tshape = transformer_shape(cfg)
    if config in CONFIGS:
        tshape = dataclasses.replace(tshape, **CONFIGS[config])
    tshape = dataclasses.replace(
        tshape,
        dtype=dtype,
        remat=remat or tshape.remat,
        scan_layers=scan_layers,
        rope_theta=cfg.pretrain.model.rope_theta,
        attention=attention or tshape.attention,
    )
    grid = cfg.data.image_size // cfg.tokenizer.model.downsample
    c = cfg.pretrain
    shape = VideoModelShape(
        transformer=TransformerShape(**dataclasses.asdict(tshape)),
        text_encoder="bpe",
        text_vocab=c.model.bpe_vocab,
        text_len=text_len or c.model.text_len,
        image_codes=image_codes,
        image_tokens=image_tokens or grid * grid,
        latent_codes=cfg.latent.model.codebook_size,
        codes_per_transition=cfg.latent.model.code_grid**2,
        latent_chunk=c.model.latent_chunk,
    )
    return cfg, shape


def time_pretrain_step(
    cfg: C.Config,
    shape: VideoModelShape,
    batch_size: int,
    *,
    fsdp: int = 1,
    steps: int = 10,
    warmup: int = 3,
    peak: float | None = None,
) -> dict:
    """The `pretrain` step on a random batch: median step time over `steps` after `warmup`, tokens/s, MFU, memory."""
    c = cfg.pretrain
    model = VideoModel(shape, rngs=nnx.Rngs(0))
    n_params = int(sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param))))
    tx = build_optimizer(C.OptimConfig(lr=c.optim.lr, weight_decay=c.optim.weight_decay), nnx.state(model, nnx.Param))
    graphdef, state = init_state(model, tx, 0)
    del model
    step = make_train_step(graphdef, tx, make_loss_fn(PretrainWeights()))
    mesh = sharding.make_mesh(fsdp=fsdp)
    sh = sharding.tree_shardings(state, mesh)
    state = jax.device_put(state, sh)
    jitted = jax.jit(step, out_shardings=(sh, None), donate_argnums=0)
    batch = sharding.shard_batch(random_batch(shape, batch_size), mesh)

    t0 = time.perf_counter()
    state, m = jitted(state, batch)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    for _ in range(warmup - 1):
        state, m = jitted(state, batch)
    jax.block_until_ready(m)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        state, m = jitted(state, batch)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    dt = statistics.median(times)
    flops = model_flops_per_step(shape, batch_size)
    mem = jax.devices()[0].memory_stats() or {}
    return {
        "devices": mesh.size,
        "params": n_params,
        "decoder_params": shape.transformer.num_params(),
        "seq_len": shape.seq_len,
        "batch": batch_size,
        "step_ms": dt * 1e3,
        "tokens_per_s": batch_size * shape.seq_len / dt,
        "model_tflops_per_step": flops / 1e12,
        "mfu": flops / dt / (peak_flops(peak) * mesh.size),
        "peak_memory_gib": mem.get("peak_bytes_in_use", 0) / 2**30,
        "compile_s": compile_s,
        "loss": float(m["loss"]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="small", help="a preset (tiny, small, paper) or one of " + ", ".join(CONFIGS))
    ap.add_argument("--batch", type=int, default=None, help="global batch (default: the preset's)")
    ap.add_argument("--remat", choices=["none", "full", "dots"], default=None)
    ap.add_argument("--dtype", choices=["float32", "bfloat16"], default="bfloat16")
    ap.add_argument("--attention", choices=["xla", "cudnn"], default=None, help="default: the preset's")
    ap.add_argument("--no-scan", action="store_true", help="unrolled layers instead of lax.scan")
    ap.add_argument("--image-tokens", type=int, default=None, help="tokens per frame (default: the preset's 8x8)")
    ap.add_argument("--image-codes", type=int, default=512)
    ap.add_argument("--text-len", type=int, default=None)
    ap.add_argument("--fsdp", type=int, default=1)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--peak", type=float, default=None, help="peak FLOP/s of one device")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    cfg, shape = pretrain_shape(
        args.config,
        dtype=args.dtype,
        remat=args.remat,
        scan_layers=not args.no_scan,
        image_tokens=args.image_tokens,
        image_codes=args.image_codes,
        text_len=args.text_len,
        attention=args.attention,
    )
    batch_size = args.batch or cfg.pretrain.run.batch_size
    timed = time_pretrain_step(
        cfg, shape, batch_size, fsdp=args.fsdp, steps=args.steps, warmup=args.warmup, peak=args.peak
    )
    t = shape.transformer
    row = {
        "config": args.config,
        "device": jax.devices()[0].device_kind,
        **{k: timed[k] for k in ("devices", "params", "decoder_params", "seq_len", "batch")},
        "dtype": args.dtype,
        "remat": t.remat,
        "scan_layers": t.scan_layers,
        "attention": t.attention,
        **{k: v for k, v in timed.items() if k not in ("devices", "params", "decoder_params", "seq_len", "batch")},
    }
    emit(row, args.out)


if __name__ == "__main__":
    main()
