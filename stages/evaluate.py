"""eval: closed-loop evaluation of a policy on the four SIMPLER Bridge tasks, and the reports over evaluations.

Stages:
- `eval` (input `policy`: a `finetune` artifact) and `eval_scratch` (a `finetune_scratch` artifact): every episode
  of the plan (`eval.tasks` x `eval.variants` x `eval.episodes` x `eval.seeds`) run on device by
  `evals.closed_loop.evaluate` in the same renderer and physics the data came from (`physics.backend`: MJX, or
  MuJoCo C on CPU threads). Writes `episodes.jsonl` (one row
  per episode: its metrics and policy calls), `summary.json` (per variant and task: success, first-success,
  grasp, consecutive grasp, moved-correct/-wrong object and the funnel (reach, grasp, lift, carry, success) with
  95 % intervals (Wilson; on the grid clustered by layout), the equal-weight random/held-out headline, with
  `eval.expert_actions` the first action against the scripted expert's; mean jerk per action
  dimension), `table.md`, `montage.mp4` (recorded successes and failures) and `actions.npz` (executed actions of
  the first episodes, for the smoothness figure). Timings go to the manifest's metrics (`time/...`) only.
- `eval_visuomotor` (a `finetune_visuomotor` artifact: the pixel baseline): the same evaluation.
- `report` (inputs `vipra_fm`, and where given `vipra_ar`, `scratch_fm`, `scratch_ar`, `baseline_fm`,
  `baseline_fm_proprio`): `report.md` and `report.json` with the paper's Table 1 layout beside the visuomotor
  baseline's columns, and `smoothness.png` (FM vs AR executed actions, mean jerk).
- `ablations` (inputs `vipra`, and where given `no_ac`, `no_sp2`, `no_la`, `plus_sp3`, `scratch`):
  `ablations.md` / `ablations.json`.
`python -m stages.pipeline eval|report|ablations` builds these with everything upstream (see stages/pipeline.py).
"""

from __future__ import annotations

import io
import json
import sys
from collections.abc import Mapping

import numpy as np

from evals import report as R
from evals import scoring
from evals.closed_loop import ChunkPolicy, EpisodeSpec, LoopConfig, PolicyAdapter, Rollouts, evaluate, plan_episodes
from evals.video import write_montage
from stages.runner import Payload, Stage
from vipra_jax.artifacts import Artifact, Store
from vipra_jax.config import Config, ConfigError
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig
from vipra_jax.loaders.policy import load_policy

# 2: grasp is SIMPLER's check_grasp (contact forces), moved_correct/-wrong are final-step values; summary.json
# names the action chunk and +SP3; 3: the funnel, grid intervals clustered by layout, the headline, eval-time knobs
SCHEMA_VERSION = 3
REPORT_SCHEMA_VERSION = 1


def _json(obj) -> bytes:
    return json.dumps(obj, indent=1, sort_keys=True, allow_nan=False).encode()


def closed_loop(cfg: Config, policy: ChunkPolicy, seed: int, log=None) -> tuple[list[EpisodeSpec], Rollouts]:
    """Every episode of the config's plan (`eval.*`, `physics.*`) with `policy`, in the order of the plan; the same
    episodes, keys and loop for any policy (in-process, or behind a server: `vipra eval-remote`)."""
    c = cfg.eval
    specs = plan_episodes(c.tasks, c.variants, c.episodes, c.seeds, c.max_steps)
    env = BridgeEnv(EnvConfig(image_size=cfg.data.image_size))
    if cfg.physics.threads < 0:
        raise ConfigError(f"physics.threads: expected >= 0 (0: every CPU core), got {cfg.physics.threads}")
    loop = LoopConfig(
        execute=c.execute_steps,
        segment=c.segment_steps,
        record=c.record_per_batch,
        backend=cfg.physics.backend,
        threads=cfg.physics.threads,
        reach_distance=c.reach_distance,
        lift_height=c.lift_height,
        expert=c.expert_actions,
    )
    return specs, evaluate(env, policy, specs, seed=seed, num_envs=c.num_envs, loop=loop, log=log)


def score(specs: list[EpisodeSpec], out: Rollouts) -> tuple[dict[str, np.ndarray], dict]:
    """SIMPLER's episode metrics and the funnel's, and the per-variant, per-task table (`summary.json`'s `table`;
    grid intervals clustered by layout)."""
    m = scoring.episode_metrics(out.steps, out.horizon)
    if all(k in out.steps for k in ("reach", "lift")):
        m.update(scoring.funnel(out.steps, out.horizon))
    if out.expert_actions is not None and out.replan is not None:
        m.update(scoring.expert_agreement(out.actions, out.expert_actions, out.replan, out.horizon))
    task = np.array([s.task for s in specs])
    variant = np.array([s.variant for s in specs])
    layout = np.array([s.episode for s in specs])
    return m, scoring.aggregate(task, variant, m, layout)


def _train_steps(art) -> int:
    """The optimiser steps of a policy artifact's whole run (the baseline's run part is its own)."""
    ft = art.manifest["config"]["finetune"]
    return int((ft["visuomotor"] if art.stage == "finetune_visuomotor" else ft)["run"]["steps"])


def run_eval(cfg: Config, inputs: Mapping[str, Artifact], seed: int) -> Payload:
    c = cfg.eval
    art = inputs["policy"]
    # the eval-time knobs win over the policy's training settings (never retraining)
    policy = load_policy(
        Store(art.path.parents[1]), art, snapshot_step=c.snapshot_step, flow_steps=c.flow_steps, noise=c.noise
    )
    if policy.image_size != cfg.data.image_size:
        raise ConfigError(
            f"data.image_size: {cfg.data.image_size}, but policy {art.stage}/{art.id} sees {policy.image_size}² frames"
        )
    if not 1 <= c.execute_steps <= policy.action.horizon:
        raise ConfigError(
            f"eval.execute_steps: {c.execute_steps}, but {art.stage}/{art.id} returns chunks of "
            f"{policy.action.horizon} actions (finetune.model.action_chunk); expected 1..{policy.action.horizon}"
        )
    specs, out = closed_loop(cfg, PolicyAdapter(policy), seed, log=lambda s: print(s, file=sys.stderr))
    m, table = score(specs, out)
    task = np.array([s.task for s in specs])
    summary = {
        "policy": {
            "artifact": f"{art.stage}/{art.id}",
            "head": policy.action.kind,
            "init": POLICY_INIT[art.stage],
            "action_attention": policy.action.action_attention,
            "action_chunk": policy.action.horizon,
            "future_frame": policy.action.future_frame_loss,
            "flow_steps": policy.model.flow.steps if policy.action.kind == "fm" else None,
            "noise": policy.model.flow.noise_scale if policy.action.kind == "fm" else None,
            # the optimiser steps behind the evaluated weights: a snapshot's, or the run's whole
            "snapshot_step": c.snapshot_step,
            "train_steps": c.snapshot_step or _train_steps(art),
        },
        "execute_steps": c.execute_steps,
        "episodes": len(specs),
        "policy_calls": int(out.policy_calls.sum()),
        "diverged_episodes": int(m["diverged"].sum()),
        "table": table,
        "headline": scoring.headline(table),
        "jerk": scoring.mean_jerk(out.actions, out.horizon).tolist(),
    }
    expert = {k: m[k] for k in m if k.startswith("expert_")}
    if expert:
        summary["expert_agreement"] = scoring.mean_by_task(task, np.array([s.variant for s in specs]), expert)
    rows = [
        {
            "task": T.TASKS[s.task].name,
            "variant": scoring.VARIANT_NAMES[s.variant],
            "episode": s.episode,
            "repeat": s.repeat,
            "horizon": int(out.horizon[i]),
            "policy_calls": int(out.policy_calls[i]),
            # the layout at reset (robot frame, metres and radians): success against where the objects were
            "source_pose": [round(float(v), 4) for v in out.poses[i, 0]],
            "target_pose": [round(float(v), 4) for v in out.poses[i, 1]],
            **{k: (int(v[i]) if k == "first_success_step" else float(v[i])) for k, v in m.items()},
        }
        for i, s in enumerate(specs)
    ]
    keep = list(range(min(c.smoothness_episodes, len(specs))))
    actions = io.BytesIO()
    np.savez(
        actions,
        actions=out.actions[keep],
        horizon=out.horizon[keep],
        task=task[keep],
        success=m["success"][keep],
    )
    files = {
        "summary.json": _json(summary),
        "episodes.jsonl": "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows).encode(),
        "table.md": (
            f"# {art.stage}/{art.id}: closed-loop evaluation\n\n"
            + R.policy_table(summary)
            + "".join(f"### funnel ({v})\n\n" + R.funnel_table({"policy": summary}, v) + "\n" for v in table)
            + R.headline_line({"policy": summary})
        ).encode(),
        "actions.npz": actions.getvalue(),
    }
    picks = R.pick_montage(m["success"], sorted(out.frames), c.montage_episodes)
    if picks:
        t_max = max(len(out.frames[i]) for i in picks)
        clips = np.stack(
            [np.pad(out.frames[i], ((0, t_max - len(out.frames[i])), (0, 0), (0, 0), (0, 0)), "edge") for i in picks]
        )
        labels = [f"{R.TASK_LABELS[T.TASKS[specs[i].task].name]} {'ok' if m['success'][i] else 'fail'}" for i in picks]
        files["montage.mp4"] = lambda p: write_montage(p, clips, fps=5.0, cols=min(4, len(picks)), labels=labels)
    grid = table.get("grid") or next(iter(table.values()))
    metrics = {
        "episodes": len(specs),
        "success": grid["average"]["success"]["rate"],
        "grasp": grid["average"]["grasp"]["rate"],
        **{f"success/{k}": v["success"]["rate"] for k, v in grid.items() if k != "average"},
        **{
            f"funnel/{k}": grid["average"][f"funnel_{k}"]["rate"]
            for k in scoring.FUNNEL
            if f"funnel_{k}" in grid["average"]
        },
        **({"headline": summary["headline"]["rate"]} if summary["headline"] else {}),
        **{f"time/{k}": v for k, v in out.timing.items()},
    }
    return Payload(files=files, metrics=metrics)


EVAL = Stage(
    "eval",
    SCHEMA_VERSION,
    ("data.image_size", "eval", "physics"),
    {"policy": "finetune"},
    run_eval,
    "Closed-loop evaluation of a ViPRA policy on the four SIMPLER Bridge tasks (batched MJX, on device).",
)
EVAL_SCRATCH = Stage(
    "eval_scratch",
    SCHEMA_VERSION,
    ("data.image_size", "eval", "physics"),
    {"policy": "finetune_scratch"},
    run_eval,
    "Closed-loop evaluation of a Scratch policy on the four SIMPLER Bridge tasks.",
)
EVAL_VISUOMOTOR = Stage(
    "eval_visuomotor",
    SCHEMA_VERSION,
    ("data.image_size", "eval", "physics"),
    {"policy": "finetune_visuomotor"},
    run_eval,
    "Closed-loop evaluation of the visuomotor baseline (pixels, no tokenizer) on the four SIMPLER Bridge tasks.",
)
# the policy stage -> `summary.json`'s policy.init, and the evaluation stage of its policies
POLICY_INIT = {"finetune": "pretrained", "finetune_scratch": "scratch", "finetune_visuomotor": "visuomotor"}

# ---------------------------------------------------------------------------------------------- reports
REPORT_COLUMNS = {
    "baseline_fm": "Baseline-FM",  # the visuomotor calibration (docs/baseline.md), and with proprio
    "baseline_fm_proprio": "Baseline-FM+P",
    "scratch_ar": "Scratch-AR",
    "vipra_ar": "ViPRA-AR",
    "scratch_fm": "Scratch-FM",
    "vipra_fm": "ViPRA-FM",
}
ABLATION_COLUMNS = {
    "vipra": "ViPRA",
    "no_ac": "ViPRA–AC",
    "no_sp2": "ViPRA–SP2",
    "no_la": "ViPRA–LA",
    "plus_sp3": "ViPRA+SP3",
    "scratch": "Scratch",
}


def _summaries(inputs: Mapping[str, Artifact], columns: Mapping[str, str]) -> dict[str, dict]:
    return {
        label: json.loads(inputs[r].file("summary.json").read_text()) for r, label in columns.items() if r in inputs
    }


def _episodes(inputs: Mapping[str, Artifact], columns: Mapping[str, str]) -> dict[str, list[dict]]:
    return {
        label: [json.loads(line) for line in inputs[r].file("episodes.jsonl").read_text().splitlines() if line]
        for r, label in columns.items()
        if r in inputs
    }


def _gaps(summaries: Mapping[str, dict], episodes: Mapping[str, list[dict]], pairs) -> tuple[str, list[dict]]:
    """Per pair (a, b) and variant: the difference of the average success, both policies' intervals side by side,
    and the paired interval of the difference over the same layouts (`scoring.paired_difference`)."""
    lines, rows = [], []
    for a, b in pairs:
        if a not in summaries or b not in summaries:
            continue
        for variant in sorted(summaries[a]["table"], key=lambda v: T.VARIANTS[v]):
            if variant not in summaries[b]["table"]:
                continue
            ra, rb = (summaries[x]["table"][variant]["average"]["success"] for x in (a, b))
            apart = ra["lo"] > rb["hi"] or rb["lo"] > ra["hi"]
            kind = "clustered by layout" if "n_eff" in ra else "Wilson"
            paired = scoring.paired_difference(episodes.get(a, []), episodes.get(b, []), variant)
            line = (
                f"{a} − {b}, average success ({variant}): {100 * (ra['rate'] - rb['rate']):+.1f} points; 95 % "
                f"intervals ({kind}) [{100 * ra['lo']:.0f}–{100 * ra['hi']:.0f}] vs [{100 * rb['lo']:.0f}–"
                f"{100 * rb['hi']:.0f}] ({'do not overlap' if apart else 'overlap'})"
            )
            if paired is not None:
                sign = "excludes 0" if paired["lo"] > 0 or paired["hi"] < 0 else "includes 0"
                line += (
                    f"; paired over the same {paired['pairs']} episodes: [{100 * paired['lo']:+.1f}, "
                    f"{100 * paired['hi']:+.1f}] ({sign})"
                )
            lines.append(line + ".\n")
            rows.append(
                {
                    "a": a,
                    "b": b,
                    "variant": variant,
                    "points": 100 * (ra["rate"] - rb["rate"]),
                    "intervals_apart": bool(apart),
                    "paired": paired,
                }
            )
    return "".join(lines), rows


def _tables(summaries: Mapping[str, dict], title: str) -> str:
    variants = sorted({v for s in summaries.values() for v in s["table"]}, key=lambda v: T.VARIANTS[v])
    parts = [f"# {title}\n"]
    for v in variants:
        parts.append(f"## {v}\n\n" + R.comparison_table(summaries, v))
    for v in variants:  # where each policy fails: the funnel, and its first actions against the expert's
        parts.append(f"## Funnel ({v}): episodes (%) that passed each stage\n\n" + R.funnel_table(summaries, v))
        if any("expert_agreement" in s for s in summaries.values()):
            parts.append(f"## First action against the expert's ({v})\n\n" + R.expert_table(summaries, v))
    headline = R.headline_line(summaries)
    return "\n".join(parts) + ("\n" + headline if headline else "")


def run_report(cfg: Config, inputs: Mapping[str, Artifact], seed: int) -> Payload:
    summaries = _summaries(inputs, REPORT_COLUMNS)
    md = _tables(summaries, "SIMPLER Bridge: success and grasp rates (%, 95 % intervals; grid: clustered by layout)")
    pairs = [("ViPRA-FM", "Scratch-FM"), ("ViPRA-AR", "Scratch-AR"), ("Baseline-FM", "ViPRA-FM")]
    pairs += [("Baseline-FM", "Scratch-FM"), ("Baseline-FM+P", "Baseline-FM")]
    gap_md, gaps = _gaps(summaries, _episodes(inputs, REPORT_COLUMNS), pairs)
    md += "\n" + gap_md
    md += "\nSources: " + ", ".join(f"{label} = {s['policy']['artifact']}" for label, s in summaries.items()) + "\n"
    files = {"report.md": md.encode(), "report.json": _json(summaries), "gaps.json": _json(gaps)}
    samples, jerk, task = {}, {}, None
    for role, label in REPORT_COLUMNS.items():
        if role not in inputs:
            continue
        with np.load(inputs[role].file("actions.npz")) as z:
            if len(z["task"]) == 0:
                continue
            task = int(z["task"][0]) if task is None else task
            hits = np.flatnonzero(z["task"] == task)
            if hits.size:
                samples[label] = z["actions"][hits[0], : int(z["horizon"][hits[0]])]
        jerk[label] = summaries[label]["jerk"]
    if samples:
        files["smoothness.png"] = lambda p: R.smoothness_figure(p, samples, jerk, task)
    metrics = {
        f"success/{label}": s["table"]["grid"]["average"]["success"]["rate"]
        for label, s in summaries.items()
        if "grid" in s["table"]
    }
    return Payload(files=files, metrics=metrics)


def run_ablations(cfg: Config, inputs: Mapping[str, Artifact], seed: int) -> Payload:
    summaries = _summaries(inputs, ABLATION_COLUMNS)
    md = _tables(summaries, "Ablations: success and grasp rates (%, 95 % intervals; grid: clustered by layout)")
    gap_md, gaps = _gaps(
        summaries, _episodes(inputs, ABLATION_COLUMNS), [("ViPRA", label) for label in summaries if label != "ViPRA"]
    )
    md += "\n" + gap_md
    md += "\nSources: " + ", ".join(f"{label} = {s['policy']['artifact']}" for label, s in summaries.items()) + "\n"
    metrics = {
        f"success/{label}": s["table"]["grid"]["average"]["success"]["rate"]
        for label, s in summaries.items()
        if "grid" in s["table"]
    }
    files = {"ablations.md": md.encode(), "ablations.json": _json(summaries), "gaps.json": _json(gaps)}
    return Payload(files=files, metrics=metrics)


def _eval_stage(role: str) -> str:
    if role.startswith("baseline"):
        return "eval_visuomotor"
    return "eval_scratch" if role.startswith("scratch") else "eval"


def _eval_inputs(columns: Mapping[str, str], required: str) -> dict[str, str]:
    return {r: _eval_stage(r) for r in columns} | {required: "eval"}


REPORT = Stage(
    "report",
    REPORT_SCHEMA_VERSION,
    (),
    _eval_inputs(REPORT_COLUMNS, "vipra_fm"),
    run_report,
    "Table 1: ViPRA-FM/AR and Scratch-FM/AR success and grasp rates, and the action-smoothness figure.",
    optional=("vipra_ar", "scratch_fm", "scratch_ar", "baseline_fm", "baseline_fm_proprio"),
)
ABLATIONS = Stage(
    "ablations",
    REPORT_SCHEMA_VERSION,
    (),
    _eval_inputs(ABLATION_COLUMNS, "vipra"),
    run_ablations,
    "The ablation table: –AC, –SP2, –LA, +SP3 and Scratch against ViPRA.",
    optional=("no_ac", "no_sp2", "no_la", "plus_sp3", "scratch"),
)
