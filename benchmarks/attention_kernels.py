"""Attention kernels on one card, in one process: "xla" (the baseline, what the models ran before) against "cudnn"
(cuDNN flash attention, `vipra_jax.models.attention`), as JSONL rows.

    python benchmarks/attention_kernels.py --out benchmarks/results/h100_attention.jsonl
    python benchmarks/attention_kernels.py --pretrain-batch 8 16 32 --remat full dots --out rows.jsonl
    python benchmarks/attention_kernels.py --size tiny          # what a CPU runs (the default on a CPU)

Rows (each with `card`, `what`, `attention`, `kernel`, `ms`, `ratio_vs_baseline` = ms / the "xla" row's ms):
- `numerics/<mask>`: one attention call of the timed models' shapes in bf16 (causal prefix and pretraining,
  the policy's suffix against its cached prefix, prefix-causal, padding with fully masked rows), the kernel's
  largest error against the float32 formula (`max_abs_err`), and its gradients' (of sum(out^2) in q, k, v) largest
  difference from XLA's gradients (`grad_max_abs_err`, beside their largest magnitude `grad_max_abs`);
- `policy_chunk`: the `--policy-config` policy's batch-1 chunk (prefix + `eval.flow_steps` Euler passes, 0: the
  policy's own `finetune.val_flow_steps`, of the action block against the prefix cache;
  `policy_latency.samplers`), median of `--repeats` calls, the two kernels' calls interleaved (both compiled and
  warmed first) so that both see the same machine;
- `pretrain_step`: the `pretrain` step of `--pretrain-config` (default `1b`: width 2048, 20 layers, 16 heads of 128,
  ~1.2B parameters with the heads) at each `--pretrain-batch` x `--remat`, bf16, median of `--steps` steps
  (`pretrain_mfu.time_pretrain_step`); tokens/s and MFU. FLOPs per step = batch x (6 x decoder matmul parameters
  x T + 6 x L x heads x head_dim x T^2 (causal scores, forward + backward: half of the T x T matrix, QK^T and PV)
  + 6 x width x predicted tokens x vocabularies (the heads)), `pretrain_mfu.model_flops_per_step`; MFU = FLOPs /
  step time / 989 TFLOP/s (dense bf16, H100 and H200 SXM), null where the card's peak is not known (a CPU).
  A configuration that runs out of memory gives a row with `error` instead of times, as does a "cudnn" call that
  cuDNN refuses at run time (the "xla" rows still come).

`kernel` is what ran: "cudnn", or "xla" with the reason cuDNN could not take the call (`cudnn_fallback`), for the
call named in the row (the pretraining and prefix calls are causal without a mask; the suffix has a mask).
`--size tiny` (the default without a GPU) shrinks every shape so the script runs in seconds on a CPU; there the
"cudnn" rows fall back to XLA and their ratios are about 1.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from policy_latency import build, inputs, samplers  # benchmarks/ is on sys.path when run as a script
from pretrain_mfu import pretrain_shape, time_pretrain_step
from rows import emit

from vipra_jax.models.attention import IMPLEMENTATIONS, attend, cudnn_fallback, reference_attention

TINY = {"policy": dict(image_tokens=4, text_len=4), "pretrain": dict(image_tokens=4, text_len=4, image_codes=16)}


def _kernel(impl: str, q_shape: tuple[int, ...], kv_len: int, dtype, has_mask: bool) -> str:
    if impl == "xla":
        return "xla"
    reason = cudnn_fallback(q_shape, kv_len, dtype, has_mask)
    return "cudnn" if not reason else f"xla ({reason})"


def _first_line(e: Exception) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0][:300] if text else ''}"


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def numerics_rows(card: str, heads: int, kv_heads: int, head_dim: int, prefix: int, seq: int) -> list[dict]:
    """Each mask at the timed shapes: the kernels' errors against the float32 formula (and XLA's gradients)."""
    k_act = 14
    tril = np.tril(np.ones((seq, seq), bool))
    prefix_lm = tril.copy()
    prefix_lm[seq - k_act :, seq - k_act :] = True
    suffix = np.concatenate([np.ones((k_act, prefix), bool), np.tril(np.ones((k_act, k_act), bool))], axis=1)
    padding = tril.copy()
    padding[:, seq - 3 :] = False  # the last 3 tokens padded: never attended to,
    padding[seq - 3 :] = False  # and their own rows fully masked
    cases = {
        "causal": (seq, seq, None, True),
        "prefix_causal": (seq, seq, prefix_lm, False),
        "suffix_vs_cached_prefix": (k_act, prefix + k_act, suffix, False),
        "padding": (seq, seq, padding, False),
    }
    rows = []
    for name, (t, s, mask, causal) in cases.items():
        kq, kk, kv = jax.random.split(jax.random.key(0), 3)
        q = jax.random.normal(kq, (1, t, heads, head_dim), jnp.bfloat16)
        k = jax.random.normal(kk, (1, s, kv_heads, head_dim), jnp.bfloat16)
        v = jax.random.normal(kv, (1, s, kv_heads, head_dim), jnp.bfloat16)
        m = None if mask is None else jnp.asarray(mask)[None, None]
        ref = reference_attention(q, k, v, m, causal)
        grads = {}
        for impl in IMPLEMENTATIONS:
            fn = jax.jit(lambda q, k, v, impl=impl, m=m, causal=causal: attend(q, k, v, m, causal, impl))
            loss = lambda q, k, v, fn=fn: (fn(q, k, v).astype(jnp.float32) ** 2).sum()  # noqa: E731
            try:
                out = fn(q, k, v)
                grads[impl] = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(q, k, v)
            except Exception as e:  # noqa: BLE001 - a kernel that cannot run is a row, not the end of the run
                if impl == "xla":
                    raise
                rows.append({"card": card, "what": f"numerics/{name}", "attention": impl, "error": _first_line(e)})
                continue
            rows.append(
                {
                    "card": card,
                    "what": f"numerics/{name}",
                    "attention": impl,
                    "kernel": _kernel(impl, q.shape, s, q.dtype, m is not None),
                    "shape": {"T": t, "S": s, "heads": heads, "kv_heads": kv_heads, "head_dim": head_dim},
                    "max_abs_err": float(jnp.abs(out.astype(jnp.float32) - ref).max()),
                    "max_abs_ref": float(jnp.abs(ref).max()),
                    "grad_max_abs_err": max(
                        float(jnp.abs(a.astype(jnp.float32) - b.astype(jnp.float32)).max())
                        for a, b in zip(grads[impl], grads["xla"], strict=True)
                    ),
                    "grad_max_abs": max(float(jnp.abs(b.astype(jnp.float32)).max()) for b in grads["xla"]),
                }
            )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", choices=["auto", "full", "tiny"], default="auto", help="auto: tiny without a GPU")
    ap.add_argument("--policy-config", default="small")
    ap.add_argument("--pretrain-config", default="1b")
    ap.add_argument("--pretrain-batch", type=int, nargs="+", default=[16])
    ap.add_argument("--remat", nargs="+", choices=["none", "full", "dots"], default=["full"])
    ap.add_argument("--image-tokens", type=int, default=256, help="pretraining tokens per frame (905-token rows)")
    ap.add_argument("--text-len", type=int, default=64, help="pretraining text positions")
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--unroll-euler", action="store_true", help="the Euler loop unrolled (FlowMatching.unroll)")
    ap.add_argument("--skip", nargs="*", default=[], choices=["numerics", "policy", "pretrain"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    tiny = args.size == "tiny" or (args.size == "auto" and jax.default_backend() != "gpu")
    card = jax.devices()[0].device_kind
    if tiny:
        args.policy_config, args.pretrain_config = "tiny", "tiny"
        args.pretrain_batch, args.repeats, args.steps = [2], 20, 5
    common = {"card": card, "size": "tiny" if tiny else "full", "baseline": "xla"}

    # (a) the policy's batch-1 chunk
    pol = TINY["policy"] if tiny else {"image_tokens": None, "text_len": None}
    if "policy" not in args.skip or "numerics" not in args.skip:
        cfg, shape = build(args.policy_config, "bfloat16", pol["image_tokens"], pol["text_len"])
        t = shape.transformer
        prefix_len = shape.text_len + 2 * (shape.image_tokens + 1)
    if "numerics" not in args.skip:
        seq = prefix_len + 14 if not tiny else 16
        for row in numerics_rows(card, t.heads, t.kv_heads, t.dim_head, prefix_len, seq + seq % 2):
            emit({**common, **row}, args.out)
    if "policy" not in args.skip:
        runs = {}
        for impl in IMPLEMENTATIONS:  # compiled and warmed first, then timed call for call in turn
            cfg, shape = build(args.policy_config, "bfloat16", pol["image_tokens"], pol["text_len"], impl)
            state, cached, _, n_params, action = samplers(cfg, shape, "bfloat16", args.unroll_euler)
            call_args = (state, inputs(shape, 1), jax.random.key(0))
            tic = time.perf_counter()
            try:
                jax.block_until_ready(cached(*call_args))
            except Exception as e:  # noqa: BLE001 - a kernel that cannot run is a row, not the end of the run
                if impl == "xla":
                    raise
                emit({**common, "what": "policy_chunk", "attention": impl, "error": _first_line(e)}, args.out)
                continue
            compile_s = time.perf_counter() - tic
            for _ in range(3):
                jax.block_until_ready(cached(*call_args))
            runs[impl] = (cached, call_args, compile_s, shape, n_params, action, cfg)
        times = {impl: [] for impl in IMPLEMENTATIONS}
        for _ in range(args.repeats):  # interleaved: both kernels see the same machine (a shared CPU, clocks)
            for impl, (fn, call_args, *_) in runs.items():
                tic = time.perf_counter()
                jax.block_until_ready(fn(*call_args))
                times[impl].append(time.perf_counter() - tic)
        base = 1e3 * statistics.median(times["xla"])
        for impl, (_, _, compile_s, shape, n_params, action, cfg) in runs.items():
            ms = 1e3 * statistics.median(times[impl])
            t = shape.transformer
            q_suffix = (1, action.horizon, t.heads, t.dim_head)
            emit(
                {
                    **common,
                    "what": "policy_chunk",
                    "config": args.policy_config,
                    "attention": impl,
                    "kernel": _kernel(impl, q_suffix, prefix_len + action.horizon, jnp.bfloat16, True),
                    "kernel_prefix": _kernel(
                        impl, (1, prefix_len, t.heads, t.dim_head), prefix_len, jnp.bfloat16, False
                    ),
                    "ms": ms,
                    "ratio_vs_baseline": ms / base,
                    "batch": 1,
                    "params": n_params,
                    "prefix_tokens": prefix_len,
                    "action_tokens": action.horizon,
                    "euler_steps": cfg.eval.flow_steps or cfg.finetune.val_flow_steps,
                    "euler_unrolled": args.unroll_euler,
                    "repeats": args.repeats,
                    "compile_s": compile_s,
                },
                args.out,
            )

    # (b) the pretraining step
    if "pretrain" not in args.skip:
        sizes = TINY["pretrain"] if tiny else {"image_tokens": args.image_tokens, "text_len": args.text_len}
        for remat in args.remat:
            for batch in args.pretrain_batch:
                base = None
                for impl in IMPLEMENTATIONS:
                    cfg, shape = pretrain_shape(args.pretrain_config, remat=remat, attention=impl, **sizes)
                    t = shape.transformer
                    row = {
                        **common,
                        "what": "pretrain_step",
                        "config": args.pretrain_config,
                        "attention": impl,
                        "kernel": _kernel(
                            impl, (batch, shape.seq_len, t.heads, t.dim_head), shape.seq_len, jnp.bfloat16, False
                        ),
                        "remat": remat,
                        "dtype": "bfloat16",
                    }
                    try:
                        timed = time_pretrain_step(cfg, shape, batch, steps=args.steps)
                    except Exception as e:  # noqa: BLE001 - out of memory, or cuDNN refusing, is a row
                        oom = "RESOURCE_EXHAUSTED" in str(e) or "out of memory" in str(e).lower()
                        if not oom and impl == "xla":
                            raise
                        error = ("out of memory: " if oom else "") + _first_line(e)
                        emit({**row, "batch": batch, "error": error}, args.out)
                        continue
                    ms = timed.pop("step_ms")
                    base = ms if impl == "xla" else base
                    timed["mfu"] = _finite(timed["mfu"])
                    emit({**row, "ms": ms, "ratio_vs_baseline": ms / base if base else None, **timed}, args.out)


if __name__ == "__main__":
    main()
