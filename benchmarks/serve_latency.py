"""Policy-server round trips over loopback: latency p50/p99 and chunks/s at 1, 8 and 64 concurrent clients.

    python benchmarks/serve_latency.py --config tiny --clients 1 8 64 [--requests 50] [--out rows.jsonl]
    python benchmarks/serve_latency.py --policy ID --store DIR ...       # a finetune artifact instead
    python benchmarks/serve_latency.py --server ws://HOST:PORT ...       # a server that is already running

The server (`vipra_jax.serving.PolicyServer`, the one `vipra serve` runs) starts in a child process, compiles its
batch sizes, and answers `/healthz`; then each of N client threads (one websocket connection each, as N robots)
sends `--requests` observations (frames t-1, t, an instruction, its own seed) one after the other. Per request:
the round trip, the server's `infer_ms` (the batch's policy call) and `queue_ms` (waiting for the batch window and
the batch before); transport = round trip - infer - queue (msgpack, websocket, loopback, Python). Without
`--policy`, the policy has random weights of the preset's shapes (BPE text: no MiniLM weights needed).

`--breakdown` adds one row of the host-side parts of a 1-client request, timed in this process (median of
`--requests` calls each, ms): decoding and checking a request, packing a reply, `Policy.act` at batch 1, the
server's own call of the same chunk (weights flattened once, device text rows), flattening the weight state
alone, and a jitted call that computes nothing over the weight state and over the flat weights (the dispatch).
"""

from __future__ import annotations

import argparse
import datetime as dt
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from rows import emit  # benchmarks/ is on sys.path when run as a script

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vipra_jax.store_env import add_store_arg, store_from_arg  # noqa: E402

INSTRUCTIONS = (
    "put the spoon on the towel",
    "put carrot on plate",
    "stack the green block on the yellow block",
    "put eggplant into yellow basket",
)


def random_policy(config: str, overrides: dict[str, str] | None = None):
    """A `Policy` of the preset's shapes (with dotted-key `overrides`) with random weights (BPE text over the four
    instructions)."""
    from flax import nnx  # noqa: PLC0415

    from vipra_jax import config as C  # noqa: PLC0415
    from vipra_jax.config_cli import override  # noqa: PLC0415
    from vipra_jax.loaders.policy import head_from_config  # noqa: PLC0415
    from vipra_jax.loaders.tokenizer import tokenizer_shape  # noqa: PLC0415
    from vipra_jax.loaders.video_model import transformer_shape  # noqa: PLC0415
    from vipra_jax.models.action_norm import ActionStats  # noqa: PLC0415
    from vipra_jax.models.text import BPETokenizer  # noqa: PLC0415
    from vipra_jax.models.video_model import VideoModelShape  # noqa: PLC0415
    from vipra_jax.models.vq_tokenizer import VQTokenizer  # noqa: PLC0415
    from vipra_jax.policy.policy import Policy, TextRows  # noqa: PLC0415

    cfg = override(C.preset(config), overrides or {})
    bpe = BPETokenizer.train(list(INSTRUCTIONS), 300)
    tshape = tokenizer_shape(cfg)
    grid = cfg.data.image_size // tshape.downsample
    shape = VideoModelShape(
        transformer=transformer_shape(cfg),
        text_encoder="bpe",
        text_vocab=bpe.vocab_size,
        text_len=cfg.pretrain.model.text_len,
        image_codes=int(np.prod(tshape.levels)),
        image_tokens=grid * grid,
        latent_codes=cfg.latent.model.codebook_size,
        codes_per_transition=cfg.latent.model.code_grid**2,
        latent_chunk=cfg.pretrain.model.latent_chunk,
    )
    model = head_from_config(cfg, shape, seed=0)
    tok = VQTokenizer(tshape, rngs=nnx.Rngs(0))
    stats = ActionStats((0.0,) * 7, (0.01,) * 6 + (1.0,))
    return Policy(model, tok, stats, TextRows("bpe", shape.text_len, bpe))


def _serve(args) -> None:
    """The child process: the server on `args.port` until killed."""
    import asyncio  # noqa: PLC0415
    import logging  # noqa: PLC0415

    from vipra_jax.serving.server import PolicyServer, ServeConfig  # noqa: PLC0415

    logging.basicConfig(level=logging.WARNING)
    if args.policy:
        from vipra_jax.loaders.policy import load_policy  # noqa: PLC0415

        store = store_from_arg(args.store)
        art = store.find(args.policy)
        policy, name = load_policy(store, art), f"{art.stage}/{art.id}"
    else:
        policy, name = random_policy(args.config), f"random {args.config}"
    server = PolicyServer(policy, {"artifact": name}, ServeConfig(batch_sizes=tuple(args.batch_sizes)))
    server.warm_up()
    asyncio.run(server.serve("127.0.0.1", args.port))


def measure(uri: str, clients: int, requests: int, warmup: int = 3) -> dict:
    from vipra_jax.serving.client import PolicyClient  # noqa: PLC0415

    conns = [PolicyClient(uri) for _ in range(clients)]
    s = conns[0].metadata["image_size"]
    frames = np.random.default_rng(0).integers(0, 256, (2, s, s, 3), dtype=np.uint8)
    rows: list[list[tuple[float, float, float, int]]] = [[] for _ in range(clients)]
    start = threading.Barrier(clients + 1)

    def robot(c: int) -> None:
        for i in range(warmup):
            conns[c].infer({"images": frames, "prompt": INSTRUCTIONS[c % 4], "seed": i})
        start.wait()
        for i in range(requests):
            tic = time.perf_counter()
            reply = conns[c].infer({"images": frames, "prompt": INSTRUCTIONS[c % 4], "seed": c * requests + i})
            rtt = 1000 * (time.perf_counter() - tic)
            t = reply["server_timing"]
            rows[c].append((rtt, t["infer_ms"], t["queue_ms"], t["batch"]))

    threads = [threading.Thread(target=robot, args=(c,)) for c in range(clients)]
    for t in threads:
        t.start()
    start.wait()
    tic = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - tic
    meta = conns[0].metadata
    for c in conns:
        c.close()
    a = np.array([r for rs in rows for r in rs])
    rtt, infer, queue, batch = a.T
    transport = rtt - infer - queue
    pct = lambda v, q: float(np.percentile(v, q))  # noqa: E731
    return {
        "benchmark": "serve_latency",
        "policy": meta.get("artifact"),
        "device": meta.get("device"),
        "clients": clients,
        "requests": int(len(a)),
        "rtt_ms_p50": pct(rtt, 50),
        "rtt_ms_p99": pct(rtt, 99),
        "infer_ms_p50": pct(infer, 50),
        "queue_ms_p50": pct(queue, 50),
        "transport_ms_p50": pct(transport, 50),
        "transport_ms_p99": pct(transport, 99),
        "mean_batch": float(batch.mean()),
        "chunks_per_s": len(a) / wall,
    }


def breakdown(config: str, requests: int) -> dict:
    """Host-side parts of a 1-client request (see the module docstring), in this process."""
    import statistics  # noqa: PLC0415

    import jax  # noqa: PLC0415

    from vipra_jax.serving import request as request_lib  # noqa: PLC0415
    from vipra_jax.serving.server import PolicyServer, ServeConfig  # noqa: PLC0415
    from vipra_jax.serving.wire import packb, unpackb  # noqa: PLC0415

    policy = random_policy(config)
    server = PolicyServer(policy, {}, ServeConfig(batch_sizes=(1,)))
    s = policy.image_size
    frames = np.random.default_rng(0).integers(0, 256, (1, 2, s, s, 3), dtype=np.uint8)
    message = packb({"images": frames[0], "prompt": INSTRUCTIONS[0], "seed": 3})
    keys, prompts = np.array([[0, 3]], np.uint32), [INSTRUCTIONS[0]]
    reply = {"actions": np.zeros((14, 7), np.float32), "server_timing": {"infer_ms": 1.0, "queue_ms": 1.0}}
    weights = policy.weights
    leaves = jax.tree.leaves(weights)
    nothing = jax.jit(lambda w: 0)

    def ms(fn) -> float:
        jax.block_until_ready(fn())  # compile / warm
        times = []
        for _ in range(requests):
            tic = time.perf_counter()
            jax.block_until_ready(fn())
            times.append(time.perf_counter() - tic)
        return 1000 * statistics.median(times)

    return {
        "benchmark": "serve_breakdown",
        "device": jax.devices()[0].device_kind,
        "weight_arrays": len(leaves),
        "unpack_and_check_ms": ms(lambda: request_lib.parse_request(unpackb(message), s)),
        "pack_reply_ms": ms(lambda: packb(reply)),
        "policy_act_ms": ms(lambda: policy.act(frames, prompts, seed=keys)),
        "server_call_ms": ms(lambda: server._act(frames, prompts, keys, None)),
        "flatten_weight_state_ms": ms(lambda: jax.tree.flatten(weights)),
        "dispatch_weight_state_ms": ms(lambda: nothing(weights)),
        "dispatch_flat_weights_ms": ms(lambda: nothing(leaves)),
        "requests": requests,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="tiny", help="preset of the random-weight policy (tiny, cpu, small)")
    p.add_argument("--policy", default=None, help="a finetune artifact instead (with --store)")
    add_store_arg(p, what="where --policy's artifact is")
    p.add_argument("--server", default=None, help="measure a running server instead of starting one")
    p.add_argument("--clients", type=int, nargs="*", default=[1, 8, 64], help="none: no server (with --breakdown)")
    p.add_argument("--requests", type=int, default=50, help="per client")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32, 64])
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--breakdown", action="store_true", help="also time the host-side parts in this process")
    p.add_argument("--out", default=None)
    p.add_argument("--_serve", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._serve:
        _serve(args)
        return
    if args.breakdown:
        row = breakdown(args.config, args.requests)
        row.update(date=dt.date.today().isoformat(), config=args.config)
        emit(row, args.out)
    if not args.clients:
        return
    proc = None
    uri = args.server
    if uri is None:
        cmd = [sys.executable, __file__, "--_serve", "--config", args.config]
        cmd += ["--store", args.store] if args.store is not None else []
        cmd += ["--port", str(args.port), "--batch-sizes", *map(str, args.batch_sizes)]
        cmd += ["--policy", args.policy] if args.policy else []
        proc = subprocess.Popen(cmd)
        uri = f"ws://127.0.0.1:{args.port}"
    try:
        if proc is not None:
            from vipra_jax.serving.client import wait_until_ready  # noqa: PLC0415

            wait_until_ready("127.0.0.1", args.port, proc)
        for n in args.clients:
            row = measure(uri, n, args.requests)
            row.update(date=dt.date.today().isoformat(), config=args.policy or args.config)
            emit(row, args.out)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(30)


if __name__ == "__main__":
    main()
