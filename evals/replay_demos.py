"""Replay the demos' own recorded actions through the closed-loop evaluation: is the action convention intact?

When a trained policy scores low in the closed loop, first rule out the path itself: executed by
`evals.closed_loop.evaluate` from the very state each demo started in, do the demos' recorded actions reproduce the
recorded episodes? If they do not, the convention between the data and the evaluation is broken (delta frame,
gripper sign, clamping, chunk slicing, reset layout), and no policy trained on that data can score.

Each demo of a `collect`-built `demos` artifact is reset exactly as `stages.collect.record` reset it: the plan
(`collect_plan.plan`) gives its task, its plan index n gives its batch (starting at n - n % collect.num_envs) and
its world in that batch, and `collect_plan.batch_key` / `world_keys` its reset key (randomised variant, robot
embodiment). The reset frame must equal the demo's first recorded frame bit for bit (jpeg demos: the reset frame
encoded at the demo's quality must decode to it), otherwise the reset was not reconstructed and the replay means
nothing. The recorded actions then run open loop through the evaluation's loop (`ReplayPolicy` chunks of 14,
executed `--execute` at a time as a policy's are) over the demo's length, or on to SIMPLER's horizon holding still
with `--to-horizon`, and `evals.scoring` scores them.

    python -m evals.replay_demos --store artifacts [--demos ID] [--max N] [--out replay.json]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jaxtyping import Array, Float, Int  # noqa: E402

from evals import scoring  # noqa: E402
from evals.closed_loop import ClosedLoop, EpisodeSpec, LoopConfig, LoopObservation, ReplayPolicy, evaluate  # noqa: E402
from vipra_jax import config as config_lib  # noqa: E402
from vipra_jax.artifacts import Artifact, ArtifactError  # noqa: E402
from vipra_jax.data import Episode, collect_plan, read_episode  # noqa: E402
from vipra_jax.data.mcap_io import encode_frame  # noqa: E402
from vipra_jax.envs import tasks as T  # noqa: E402
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig  # noqa: E402
from vipra_jax.store_env import add_store_arg, command_prog, store_from_arg  # noqa: E402

CHUNK = 14  # actions per chunk, as the policies' (the evaluation executes `execute` of them, then asks again)


class ReplayError(ValueError):
    """A demos artifact that cannot be replayed; the message names the artifact or file and what was expected."""


# ---------------------------------------------------------------------------------------------- the loop
@dataclass(frozen=True)
class DemoSpec(EpisodeSpec):
    """An episode whose reset key is the collect stage's for this demo (not one derived from the eval seed)."""

    reset_key: tuple[int, ...] = ()

    def key(self, seed: int) -> Array:
        del seed
        return jnp.asarray(np.array(self.reset_key, np.uint32))


class DemoReplayLoop(ClosedLoop):
    """The evaluation's loop, reset as `collect` reset the demos, each world told which demo it replays.

    `ClosedLoop` derives an episode's reset key from its key by a split; `collect` resets with the world key
    itself, so the reset is redone with the key as given. The policy's carry is the spec's `episode` field: the
    demo's row of the replay table.
    """

    def _reset(self, keys, task, variant, episode, text):
        # one reset, with the world key itself (tracing the base class's reset too would double the program)
        _, k_pol, k_run = self._keys(keys)
        states = jax.vmap(lambda k, t, v: self.env.reset_to(k, t, v, 0, 0))(keys, task, variant)
        return self._loop(states, k_pol, k_run, text).replace(carry=episode)

    def _native_initial(self, keys, task, variant, episode):
        # as `collect` resets under native physics: the world key itself, episode 0, the first embodiment
        _, k_pol, k_run = self._keys(keys)
        zeros = jnp.zeros_like(task)
        start, inputs = jax.vmap(self._native(task.shape[0]).initial)(keys, task, variant, zeros, zeros)
        return start, inputs, k_pol, k_run

    def _native_reset(self, keys, task, variant, episode, text):
        return super()._native_reset(keys, task, variant, episode, text).replace(carry=episode)


class DemoReplayPolicy(ReplayPolicy):
    """`ReplayPolicy` with a table per demo: world b gets `tables[carry[b], t : t + horizon]` at step t."""

    def __init__(self, tables: Float[np.ndarray, "E T 7"], horizon: int = CHUNK):
        super().__init__(tables, horizon)

    def init(self, keys, states):
        return jnp.zeros(keys.shape[0], jnp.int32)  # replaced by the demo rows (`DemoReplayLoop`)

    def __call__(self, table, obs: LoopObservation, carry: Int[Array, " B"]):
        rows = jnp.minimum(obs.step + jnp.arange(self.horizon), table.shape[1] - 1)
        return table[carry[:, None], rows[None, :]], carry


# ---------------------------------------------------------------------------------------------- the demos
@dataclass(frozen=True)
class Demo:
    index: int  # row in the artifact's index.json (its file is episodes/demos_<index>.mcap)
    file: str
    task: int
    split: str
    reset_key: tuple[int, ...]
    episode: Episode


def collect_config(demos: Artifact) -> config_lib.Config:
    """The config `collect` built this artifact with (refused: other stages, ingested demos)."""
    where = f"{demos.stage}/{demos.id}"
    if demos.stage != "demos":
        raise ReplayError(f"{where}: expected a demos artifact (stage 'demos'), got stage {demos.stage!r}")
    if "collect" not in demos.config:
        raise ReplayError(
            f"{where}: config has no 'collect' section (ingested demos?): only demos recorded by the collect stage "
            "can be reset to their first state and replayed"
        )
    return config_lib.from_dict({k: demos.config[k] for k in ("data", "collect")})


def reset_keys(cfg: config_lib.Config, seed: int, n: int) -> Int[np.ndarray, "N 2"]:
    """The reset keys of the first n planned demos, as `collect.record` drew them batch by batch."""
    stream, m = collect_plan.stream_seed(seed, "demos"), cfg.collect.num_envs
    keys = []
    for start in range(0, n, m):
        batch, _ = collect_plan.world_keys(collect_plan.batch_key(stream, start), m)
        keys.extend(np.asarray(batch)[: n - start])
    return np.stack(keys)


def load_demos(demos: Artifact, max_demos: int = 0) -> tuple[config_lib.Config, list[Demo]]:
    cfg = collect_config(demos)
    where = f"demos/{demos.id}"
    index = json.loads(demos.file("index.json").read_text())
    plan = collect_plan.demo_plan_at(cfg)
    # each row's place in the plan (rows of dropped, diverged episodes are missing, spares stand in after the plan's
    # end; older artifacts: in order)
    at = [row.get("plan_index", i) for i, row in enumerate(index)]
    if any(a not in plan for a in at) or at != sorted(set(at)):
        planned = len(collect_plan.plan(cfg, "demos"))
        raise ReplayError(
            f"{where}: index.json's {len(index)} rows do not map in order onto the {planned} demos (and spares) its "
            "collect config plans (plan_index)"
        )
    n = min(len(index), max_demos) if max_demos > 0 else len(index)
    keys = reset_keys(cfg, demos.seed, at[n - 1] + 1) if n else np.zeros((0, 2), np.uint32)
    stream = collect_plan.stream_seed(demos.seed, "demos")
    out = []
    for i, row in enumerate(index[:n]):
        p = plan[at[i]]
        ep = read_episode(demos.file(row["file"]))
        name = T.TASKS[p.task].name
        if row["task"] != name or ep.meta.task != name:
            raise ReplayError(f"{row['file']}: task {ep.meta.task!r} (index {row['task']!r}), its plan says {name!r}")
        if ep.actions is None:
            raise ReplayError(f"{row['file']}: no /action channel; a demo needs its actions to be replayed")
        if ep.meta.seed != stream or ep.meta.embodiment != collect_plan.EMBODIMENTS[0]:
            raise ReplayError(
                f"{row['file']}: metadata seed {ep.meta.seed} / embodiment {ep.meta.embodiment!r}, expected the "
                f"demos stream seed {stream} and {collect_plan.EMBODIMENTS[0]!r}"
            )
        out.append(Demo(i, row["file"], p.task, row.get("split", "train"), tuple(int(k) for k in keys[at[i]]), ep))
    return cfg, out


def as_stored(frame: np.ndarray, frame_format: str, jpeg_quality: int) -> np.ndarray:
    """The frame as the demo file would hold it (png: itself; jpeg: encoded at the quality, decoded)."""
    if frame_format == "png":
        return frame
    data = encode_frame(frame, frame_format, jpeg_quality)
    return np.ascontiguousarray(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1])


def replay_table(
    demos: list[Demo], horizons: list[int], convert: Callable[[np.ndarray], np.ndarray] | None = None
) -> Float[np.ndarray, "E T 7"]:
    """Each demo's actions (through `convert`, e.g. a deliberately broken convention), then zero deltas with the
    last gripper command up to its horizon (holding still keeps a held object held and a released one released)."""
    t_max = max(horizons)
    table = np.zeros((len(demos), t_max, 7), np.float32)
    for i, d in enumerate(demos):
        a = d.episode.actions if convert is None else np.asarray(convert(d.episode.actions.copy()), np.float32)
        table[i, : len(a)] = a
        table[i, len(a) :, 6] = a[-1, 6]
    return table


# ---------------------------------------------------------------------------------------------- replay
@functools.cache
def _replay_loop(
    image_size: int, num_envs: int, segment: int, backend: str = "mjx", threads: int = 0
) -> tuple[BridgeEnv, DemoReplayLoop]:
    """One env and compiled loop per shape: replays of other tables (other demos, a broken convention) reuse it."""
    env = BridgeEnv(EnvConfig(image_size=image_size))  # as collect and the eval stage build it
    policy = DemoReplayPolicy(np.zeros((1, 1, 7), np.float32), CHUNK)
    loop = DemoReplayLoop(env, policy, segment, num_envs, backend, threads)
    return loop.env, loop  # the loop's env: a `WarpEnv` for backend warp


def replay(
    demos_art: Artifact,
    *,
    max_demos: int = 0,
    num_envs: int = 8,
    execute: int = 7,
    to_horizon: bool = False,
    convert: Callable[[np.ndarray], np.ndarray] | None = None,
    backend: str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict:
    """Replay the demos; {"demos": per-demo rows, "tasks": per-task summary (and "all"), ...} as JSON values."""
    cfg, demos = load_demos(demos_art, max_demos)
    if not demos:
        raise ReplayError(f"demos/{demos_art.id}: no demos to replay")
    fmt = demos_art.config["data"].get("frame_format", "jpeg")  # demos schema < 3 stored jpeg frames only
    quality = int(demos_art.config["data"].get("jpeg_quality", 90))
    lengths = np.array([d.episode.num_steps for d in demos], np.int32)
    horizons = [
        max(int(n), int(T.TASK_MAX_STEPS[d.task])) if to_horizon else int(n)
        for d, n in zip(demos, lengths, strict=True)
    ]
    table = replay_table(demos, horizons, convert)
    num_envs = min(num_envs, len(demos))
    segment = min(max(horizons), 60)
    # the physics the demos were recorded in (`physics.backend`; MJX before the native backend existed)
    backend = demos_art.config.get("physics", {}).get("backend", "mjx") if backend is None else backend
    env, closed_loop = _replay_loop(cfg.data.image_size, num_envs, segment, backend)
    specs = [
        DemoSpec(d.task, T.RANDOM, i, 0, h, reset_key=d.reset_key)
        for i, (d, h) in enumerate(zip(demos, horizons, strict=True))
    ]
    out = evaluate(
        env,
        DemoReplayPolicy(table, CHUNK),
        specs,
        seed=0,
        num_envs=num_envs,
        # every episode's frames come back
        loop=LoopConfig(execute=execute, segment=segment, record=num_envs, backend=backend),
        closed_loop=closed_loop,
        log=log,
    )
    at_end = scoring.episode_metrics(out.steps, lengths)  # what the recording measured: its last step
    at_horizon = scoring.episode_metrics(out.steps, out.horizon)
    rows = []
    for i, d in enumerate(demos):
        n, ep = int(lengths[i]), d.episode
        frames = out.frames[i][:n]
        first = as_stored(frames[0], fmt, quality)
        row = {
            "demo": d.index,
            "file": d.file,
            "task": T.TASKS[d.task].name,
            "split": d.split,
            "steps": n,
            "recorded_success": bool(ep.meta.success),
            "success": bool(at_end["success"][i] > 0),
            "first_success": bool(at_end["first_success"][i] > 0),
            "first_success_step": int(at_end["first_success_step"][i]),
            "grasp": bool(at_end["grasp"][i] > 0),
            "reset_frame_equal": bool(np.array_equal(first, ep.frames[0])),
            "reset_frame_max_diff": int(np.abs(first.astype(np.int16) - ep.frames[0]).max()),
            # pixels drift with the physics; jpeg demos add their own error on top
            "frame_max_diff": int(np.abs(frames.astype(np.int16) - ep.frames).max()),
            "executed_equals_table": bool(np.array_equal(out.actions[i, : out.horizon[i]], table[i, : out.horizon[i]])),
        }
        if to_horizon:
            row |= {"horizon": int(out.horizon[i]), "success_at_horizon": bool(at_horizon["success"][i] > 0)}
        if ep.proprio is not None:
            dev = np.linalg.norm(out.proprio[i, :n, :3] - ep.proprio[:, :3], axis=-1)
            row["tcp_max_deviation_mm"] = float(1000 * dev.max())
        row["agree"] = row["success"] == row["recorded_success"]
        rows.append(row)
    return {
        "demos_artifact": f"demos/{demos_art.id}",
        "execute_steps": execute,
        "backend": backend,
        "chunk": CHUNK,
        "to_horizon": to_horizon,
        "frame_format": fmt,
        "tasks": summarise(rows),
        "demos": rows,
    }


def summarise(rows: list[dict]) -> dict[str, dict]:
    """Per task (and "all"): counts and rates of the per-demo rows."""
    groups = {name: [r for r in rows if r["task"] == name] for name in dict.fromkeys(r["task"] for r in rows)}
    groups["all"] = rows
    out = {}
    for name, rs in groups.items():
        mean = lambda k, rs=rs: float(np.mean([r[k] for r in rs]))  # noqa: E731
        s = {
            "demos": len(rs),
            "recorded_success": mean("recorded_success"),
            "success": mean("success"),
            "first_success": mean("first_success"),
            "grasp": mean("grasp"),
            "agreement": mean("agree"),
            "reset_frames_equal": sum(r["reset_frame_equal"] for r in rs),
            "executed_equals_table": sum(r["executed_equals_table"] for r in rs),
        }
        if "success_at_horizon" in rs[0]:
            s["success_at_horizon"] = mean("success_at_horizon")
        if all("tcp_max_deviation_mm" in r for r in rs):
            s["tcp_max_deviation_mm"] = max(r["tcp_max_deviation_mm"] for r in rs)
        out[name] = s
    return out


def table(result: dict) -> str:
    cols = ["demos", "recorded", "replay", "first", "grasp", "agree", "reset ==", "TCP dev (mm)"]
    horizon = result["to_horizon"]
    if horizon:
        cols.insert(4, "at horizon")
    lines = ["| task | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    pct = lambda v: f"{100 * v:.0f} %"  # noqa: E731
    for name, s in result["tasks"].items():
        cells = [
            str(s["demos"]),
            pct(s["recorded_success"]),
            pct(s["success"]),
            pct(s["first_success"]),
            pct(s["grasp"]),
            pct(s["agreement"]),
            f"{s['reset_frames_equal']}/{s['demos']}",
            f"{s['tcp_max_deviation_mm']:.2f}" if "tcp_max_deviation_mm" in s else "-",
        ]
        if horizon:
            cells.insert(4, pct(s["success_at_horizon"]))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def verdict(result: dict) -> tuple[bool, str]:
    """(ok, one line): ok when every reset was reconstructed, every recorded action executed and outcomes agree."""
    s, n = result["tasks"]["all"], result["tasks"]["all"]["demos"]
    if s["reset_frames_equal"] < n:
        return False, (
            f"RESET MISMATCH: {n - s['reset_frames_equal']}/{n} reset frames differ from the demos' first frames: "
            "the demos' layouts were not reconstructed (collect's key stream or the env changed), the replay is void"
        )
    if s["executed_equals_table"] < n:
        bad = n - s["executed_equals_table"]
        return (
            False,
            f"ACTION MISMATCH: in {bad}/{n} demos the loop executed other actions than the table (chunk slicing)",
        )
    if s["agreement"] < 1:
        k = round(s["agreement"] * n)
        return False, (
            f"OUTCOME MISMATCH: replay success {100 * s['success']:.0f} % vs recorded "
            f"{100 * s['recorded_success']:.0f} % ({k}/{n} demos agree): the action convention between data and "
            "evaluation is suspect"
        )
    return True, f"ok: {n}/{n} replays reproduce their recorded outcome (success {100 * s['success']:.0f} %)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog=command_prog("python -m evals.replay_demos"),
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_store_arg(ap)
    ap.add_argument("--demos", default="", help="demos artifact id (prefix, or demos/ID); default: the latest")
    ap.add_argument("--max", type=int, default=0, help="replay only the first N demos (0: all)")
    ap.add_argument("--num-envs", type=int, default=8, help="demos simulated at once")
    ap.add_argument("--execute", type=int, default=7, help="actions executed per 14-action chunk (1..14)")
    ap.add_argument("--to-horizon", action="store_true", help="hold still after the demo up to SIMPLER's horizon")
    ap.add_argument(
        "--backend",
        choices=("mjx", "native", "warp"),
        default=None,
        help="physics (default: the one the demos were made in)",
    )
    ap.add_argument("--out", default="", help="write the JSON summary here")
    args = ap.parse_args(argv)
    try:
        store = store_from_arg(args.store)
        ref = args.demos if "/" in args.demos else f"demos/{args.demos}"
        art = store.find(ref) if args.demos else store.latest("demos")
        result = replay(
            art,
            max_demos=args.max,
            num_envs=args.num_envs,
            execute=args.execute,
            to_horizon=args.to_horizon,
            backend=args.backend,
            log=lambda s: print(s, file=sys.stderr),
        )
    except (ArtifactError, ReplayError, ValueError) as e:
        print(f"replay_demos: {e}", file=sys.stderr)
        return 2
    ok, line = verdict(result)
    result["ok"], result["verdict"] = ok, line
    print(f"# {result['demos_artifact']}: recorded actions replayed through the closed loop\n")
    print(table(result))
    print(line)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
