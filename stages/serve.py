"""`vipra serve` and `vipra eval-remote`: a finetuned policy behind openpi's websocket protocol, and the closed-loop
evaluation driven through it (docs/serving.md).

vipra serve --policy ID [--store DIR] [--host 127.0.0.1] [--port 8000] [--batch-sizes 1,2,4,8,16,32,64]
            [--window-ms 2] [--api-key KEY] [--seed 0] [--max-message-mib 4] [--eval.flow_steps N] [--eval.noise X]
vipra eval-remote --server ws://HOST:PORT [--like eval/ID | --preset P --eval.key V ...] [--seed 0]
            [--clients N] [--api-key KEY] [--out DIR]

`eval-remote --like ID` runs the plan of that eval artifact (its config and seed) through the server and compares
its table with the artifact's: exit 0 when they are equal, 1 when they differ (both printed).
The server samples with the eval's inference knobs (`--eval.flow_steps`, 0: the policy's own; `--eval.noise`),
reports them in its metadata, and `eval-remote` refuses a plan whose knobs differ from the server's.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from stages.runner import seed_arg
from vipra_jax import config as config_lib
from vipra_jax.artifacts import ArtifactError, Store
from vipra_jax.config import ConfigError
from vipra_jax.store_env import add_store_arg, run_command, store_from_arg

API_KEY_ENV = "VIPRA_API_KEY"
POLICY_STAGES = ("finetune", "finetune_scratch", "finetune_visuomotor")


class ServerError(Exception):
    """The server cannot listen where it was told, or `eval-remote` cannot reach it (one line, exit 2)."""


def control_hz(store: Store, art) -> float:
    """The rate the policy's actions were recorded at: its demos artifact's `data.fps` (the policy's own manifest
    does not hold it); the schema's default where that artifact is not in this store."""
    demos = art.inputs.get("demos")
    if demos and store.exists("demos", demos):
        return float(store.load("demos", demos).config.get("data", {}).get("fps", config_lib.DataConfig().fps))
    return config_lib.DataConfig().fps


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated batch sizes like 1,2,4,8, got {text!r}") from None
    if not sizes or min(sizes) < 1 or list(sizes) != sorted(set(sizes)) or max(sizes) > 4096:
        raise argparse.ArgumentTypeError(f"expected increasing batch sizes in 1..4096, got {text!r}")
    return sizes


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port in 0..65535 (0: any free one), got {text!r}")
    return port


def serve_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="vipra serve", description="Serve a finetune artifact over websockets.")
    p.add_argument("--policy", required=True, metavar="ID", help="a finetune or finetune_scratch artifact (prefix)")
    add_store_arg(p)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    p.add_argument("--port", type=_port, default=8000)
    p.add_argument("--batch-sizes", type=_sizes, default=(1, 2, 4, 8, 16, 32, 64), help="compiled batch shapes")
    p.add_argument("--window-ms", type=float, default=2.0, help="how long a request waits for others to batch with")
    p.add_argument("--api-key", default=os.environ.get(API_KEY_ENV), help=f"required key (default ${API_KEY_ENV})")
    p.add_argument("--seed", type=seed_arg, default=0, help="noise keys of requests that bring no rng/seed")
    p.add_argument("--max-message-mib", type=float, default=4.0, help="larger messages close their connection")
    p.epilog = "--eval.flow_steps N (FM Euler steps; 0: the policy's own) and --eval.noise X (FM initial noise)."
    return run_command(lambda: _serve(p, argv), ValueError, ServerError)


def _serve(p: argparse.ArgumentParser, argv: Sequence[str]) -> int:
    from vipra_jax.loaders.policy import load_policy, recorded_flow, sampling_knobs  # noqa: PLC0415
    from vipra_jax.serving.server import PolicyServer, ServeConfig  # noqa: PLC0415

    knobs, rest = sampling_knobs(argv, "vipra serve")
    args = p.parse_args(rest)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    store = store_from_arg(args.store)
    art = store.find(args.policy)
    if art.stage not in POLICY_STAGES:
        raise ArtifactError(
            f"--policy {args.policy}: {art.stage}/{art.id} is not a policy ({', '.join(POLICY_STAGES)})"
        )
    config = ServeConfig(
        batch_sizes=args.batch_sizes,
        window_ms=args.window_ms,
        seed=args.seed,
        api_key=args.api_key or None,
        max_message_bytes=int(args.max_message_mib * 2**20),
    )
    policy = load_policy(store, art, flow_steps=knobs.flow_steps, noise=knobs.noise)
    own_steps = recorded_flow(art).steps
    fm = policy.action.kind == "fm"
    server = PolicyServer(
        policy,
        {
            "artifact": f"{art.stage}/{art.id}",
            "code_version": art.code.version,
            "control_hz": control_hz(store, art),
            "text_encoder": policy.text.encoder,
            # the inference knobs it samples with, and the policy's own steps (what eval.flow_steps 0 means)
            "flow_steps": policy.model.flow.steps if fm else None,
            "noise": policy.model.flow.noise_scale if fm else None,
            "own_flow_steps": own_steps if fm else None,
        },
        config,
    )
    times = server.warm_up()
    logging.getLogger("vipra.serve").info(
        "compiled batch sizes %s in %.1f s", ",".join(map(str, times)), sum(times.values())
    )
    import asyncio  # noqa: PLC0415

    try:
        asyncio.run(server.serve(args.host, args.port))
    except KeyboardInterrupt:
        pass
    except OSError as e:  # the port is taken, or the address is not this machine's
        raise ServerError(f"--host {args.host} --port {args.port}: {e.strerror or e}") from e
    return 0


def eval_remote_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="vipra eval-remote",
        description="The closed-loop Bridge evaluation with the policy behind a `vipra serve` server.",
        epilog="Without --like: --preset and dotted overrides (--eval.episodes 24 ...) give the plan.",
    )
    p.add_argument("--server", required=True, help="ws://HOST:PORT")
    p.add_argument("--like", default=None, metavar="ID", help="an eval artifact: run its plan, compare its table")
    add_store_arg(p, what="where --like's artifact is")
    p.add_argument("--seed", type=seed_arg, default=None, help="the eval seed (default: --like's, else 0)")
    p.add_argument("--clients", type=int, default=1, help="concurrent connections ('robots'), >= 1")
    p.add_argument("--api-key", default=os.environ.get(API_KEY_ENV))
    p.add_argument("--out", default=None, help="write summary.json and episodes.jsonl here")
    return run_command(lambda: _eval_remote_plan(p, argv), ServerError)


def _eval_remote_plan(p: argparse.ArgumentParser, argv: Sequence[str]) -> int:
    cfg, rest = config_lib.parse_args(argv)
    args = p.parse_args(rest)
    if args.clients < 1:
        raise ConfigError(f"--clients: expected >= 1, got {args.clients}")
    like = None
    if args.like:
        like = store_from_arg(args.store).find(args.like)
        if like.stage not in ("eval", "eval_scratch"):
            raise ArtifactError(f"--like {args.like}: {like.stage}/{like.id} is not an eval artifact")
        cfg = config_lib.from_dict(like.manifest["config"])
    seed = args.seed if args.seed is not None else (like.seed if like else 0)
    return _eval_remote(cfg, seed, args, like)


def _eval_remote(cfg, seed: int, args, like) -> int:
    import numpy as np  # noqa: PLC0415

    from evals import report as R  # noqa: PLC0415
    from evals.remote import RemotePolicyAdapter  # noqa: PLC0415
    from stages.evaluate import closed_loop, score  # noqa: PLC0415

    try:
        policy = RemotePolicyAdapter(args.server, args.clients, args.api_key or None)
    except (OSError, TimeoutError) as e:
        raise ServerError(f"--server {args.server}: cannot connect ({e})") from e
    except Exception as e:  # websockets' handshake errors (401: a missing or wrong API key)
        raise ServerError(f"--server {args.server}: {type(e).__name__}: {e}") from e
    try:
        meta = policy.metadata
        if policy.image_size != cfg.data.image_size:
            raise ConfigError(
                f"data.image_size: {cfg.data.image_size}, but the server's policy {meta.get('artifact')} sees "
                f"{policy.image_size}² frames"
            )
        if not 1 <= cfg.eval.execute_steps <= policy.horizon:
            raise ConfigError(f"eval.execute_steps: {cfg.eval.execute_steps}, expected 1..{policy.horizon}")
        check_sampling(cfg.eval, meta)
        specs, out = closed_loop(cfg, policy, seed, log=lambda s: print(s, file=sys.stderr))
    finally:
        policy.close()
    m, table = score(specs, out)
    summary = {
        "policy": {"artifact": meta.get("artifact"), "server": args.server, "clients": args.clients},
        "execute_steps": cfg.eval.execute_steps,
        "episodes": len(specs),
        "seed": seed,
        "table": table,
        "server_timing": _timing_summary(policy.timings),
    }
    print(R.policy_table(summary))
    if args.out:
        out_dir = Path(args.out)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True))
        rows = [
            {"task": s.task, "variant": s.variant, "episode": s.episode, "repeat": s.repeat, "success": float(v)}
            for s, v in zip(specs, m["success"], strict=True)
        ]
        (out_dir / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        np.savez(out_dir / "actions.npz", actions=out.actions, horizon=out.horizon)  # executed, per episode
    if like is None:
        return 0
    theirs = json.loads(like.file("summary.json").read_text())["table"]
    if theirs == table:
        print(f"the table equals {like.stage}/{like.id}'s (in-process) for every variant, task and metric")
        return 0
    print(f"the table DIFFERS from {like.stage}/{like.id}'s (in-process):\n" + R.policy_table({"table": theirs}))
    return 1


def check_sampling(c: config_lib.EvalConfig, meta: dict) -> None:
    """Refuse a plan whose inference knobs are not the ones the server samples with (the server applies them)."""
    if meta.get("flow_steps") is None:  # an AR policy: greedy decoding reads neither knob
        return
    want = c.flow_steps or meta.get("own_flow_steps")
    if want != meta["flow_steps"] or c.noise != meta.get("noise"):
        raise ConfigError(
            f"eval.flow_steps {c.flow_steps}, eval.noise {c.noise}: the server samples with {meta['flow_steps']} "
            f"Euler steps and noise {meta.get('noise')}; start it with --eval.flow_steps {c.flow_steps} "
            f"--eval.noise {c.noise}"
        )


def _timing_summary(timings: list[dict]) -> dict:
    import numpy as np  # noqa: PLC0415

    if not timings:
        return {}
    out = {}
    for k in ("infer_ms", "queue_ms", "batch"):
        v = np.array([t[k] for t in timings if k in t], float)
        if len(v):
            out[k] = {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "mean": float(v.mean())}
    out["requests"] = len(timings)
    return out
