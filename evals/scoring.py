"""SIMPLER's episode metrics from per-step records, and per-task aggregates with Wilson 95 % intervals.

Per episode (SIMPLER's evaluator and `evaluate()`), over its own horizon (60 steps; eggplant 120):
- success: the source on the target at the **final** step (SIMPLER's evaluator; the primary metric);
- first_success: on the target at any step (LAPA's loop breaks at the first success: more lenient);
- grasp: the source ever held between both fingers; consecutive_grasp: held for >= 5 consecutive steps;
- moved_correct / moved_wrong: at the final step, the source (the other object) has moved > 3 cm since the start
  and more than the other one (SIMPLER overwrites them every step, so its episode value is the last step's).
A task's rate is the mean over its episodes; the average row is the mean of the task rates (the paper's AVG).

The funnel (`funnel`), each stage requiring the ones before it: reach (the TCP near the source, `funnel_step`),
grasp (check_grasp while or after reaching), lift (held and raised), carry (the source passed the task's own
on-target test after a lift), success (the final-step success after a carry; a success by pushing the source onto
the target counts in `success` but not here).

Intervals (`aggregate`): Wilson 95 % where every episode draws its own layout (random, held_out); on the grid,
whose 24 layouts per task are fixed so that repeats of a layout are not independent, a Wilson interval at the
design-effect sample size of the clusters (`clustered_rate`; see docs/design.md,
"Funnel, knobs, budgets, intervals"). Two policies' difference (`paired_difference`): paired over the same layouts.
Everything here is numpy and pure.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from jaxtyping import Float, Int

from vipra_jax.envs import tasks as T
from vipra_jax.envs.metrics import CONSECUTIVE_GRASP

EPISODE_METRICS = ("success", "first_success", "grasp", "consecutive_grasp", "moved_correct", "moved_wrong")
FUNNEL = ("reach", "grasp", "lift", "carry", "success")  # the stages, in order
FUNNEL_METRICS = tuple(f"funnel_{k}" for k in FUNNEL)
VARIANT_NAMES = {v: k for k, v in T.VARIANTS.items()}


def longest_run(flags: Float[np.ndarray, "E T"]) -> Int[np.ndarray, " E"]:
    """Length of the longest run of consecutive non-zero steps in each row."""
    best = np.zeros(flags.shape[0], np.int64)
    run = np.zeros(flags.shape[0], np.int64)
    for t in range(flags.shape[1]):
        run = np.where(flags[:, t] > 0, run + 1, 0)
        best = np.maximum(best, run)
    return best


def episode_metrics(
    steps: Mapping[str, Float[np.ndarray, "E T"]], horizon: Int[np.ndarray, " E"]
) -> dict[str, np.ndarray]:
    """Per-episode metrics (0/1 floats, plus `first_success_step`: -1 if never) from per-step records.

    With a `diverged` record (the MJX physics went non-finite and the world was held, `BridgeEnv.step`), such an
    episode keeps what it did before, but its final-step results (success, moved_*) count as failures: a held world
    is the simulator's fault, not a placement by the policy.
    """
    horizon = np.asarray(horizon)
    e, t = steps["success"].shape
    if horizon.shape != (e,) or horizon.min() < 1 or horizon.max() > t:
        raise ValueError(f"horizon: expected {e} values in 1..{t}, got shape {horizon.shape}")
    live = np.arange(t)[None] < horizon[:, None]
    masked = {k: np.where(live, np.asarray(v), 0.0) for k, v in steps.items()}
    ever = lambda k: masked[k].max(axis=1)  # noqa: E731
    diverged = ever("diverged") if "diverged" in masked else np.zeros(e, np.float32)
    final = lambda k: masked[k][np.arange(e), horizon - 1] * (1.0 - diverged)  # noqa: E731
    success_any = ever("success")
    return {
        "success": final("success"),
        "first_success": success_any,
        "first_success_step": np.where(success_any > 0, masked["success"].argmax(axis=1) + 1, -1),
        "grasp": ever("grasp"),
        "consecutive_grasp": (longest_run(masked["grasp"]) >= CONSECUTIVE_GRASP).astype(np.float32),
        "moved_correct": final("moved_correct"),
        "moved_wrong": final("moved_wrong"),
        "diverged": diverged,
    }


def funnel(steps: Mapping[str, Float[np.ndarray, "E T"]], horizon: Int[np.ndarray, " E"]) -> dict[str, np.ndarray]:
    """Per episode, 0/1 for each stage of `FUNNEL` (`funnel_reach` .. `funnel_success`); each stage counts only
    from the first step of the stage before it, so the shares fall stage by stage. Needs the `reach` and `lift`
    per-step records of `evals.closed_loop.FUNNEL_STEPS`."""
    horizon = np.asarray(horizon)
    e, t = steps["success"].shape
    live = np.arange(t)[None] < horizon[:, None]
    diverged = np.where(live, steps["diverged"], 0).max(axis=1) if "diverged" in steps else np.zeros(e)
    tests = [steps["reach"], steps["grasp"], steps["lift"], steps["src_on_target"]]
    first = np.zeros(e, np.int64)  # the step from which the next stage may count
    passed = np.ones(e, bool)
    out = {}
    for name, flags in zip(FUNNEL[:-1], tests, strict=True):
        hit = (np.asarray(flags) > 0) & live & (np.arange(t)[None] >= first[:, None])
        passed = passed & hit.any(axis=1)
        first = np.where(hit.any(axis=1), hit.argmax(axis=1), t)
        out[f"funnel_{name}"] = passed.astype(np.float32)
    final = np.asarray(steps["success"])[np.arange(e), horizon - 1] > 0
    out["funnel_success"] = (passed & final & (diverged == 0)).astype(np.float32)
    return out


def expert_agreement(
    actions: Float[np.ndarray, "E T 7"],
    expert: Float[np.ndarray, "E T 7"],
    replan: Float[np.ndarray, "E T"],
    horizon: Int[np.ndarray, " E"],
) -> dict[str, np.ndarray]:
    """Per episode, over its replanning steps: the mean |translation| and |rotation| difference (L2 of dims 0-2 and
    3-5) between the policy's first executed action and the scripted expert's in the same state, and the share of
    replans whose gripper command has the expert's sign (open > 0, close < 0)."""
    live = (np.arange(replan.shape[1])[None] < np.asarray(horizon)[:, None]) & (np.asarray(replan) > 0)
    count = np.maximum(live.sum(axis=1), 1)
    diff = np.asarray(actions) - np.asarray(expert)
    mean = lambda x: np.where(live, x, 0.0).sum(axis=1) / count  # noqa: E731
    agree = np.sign(np.asarray(actions)[..., 6]) == np.sign(np.asarray(expert)[..., 6])
    return {
        "expert_pos_error": mean(np.linalg.norm(diff[..., :3], axis=-1)),
        "expert_rot_error": mean(np.linalg.norm(diff[..., 3:6], axis=-1)),
        "expert_gripper_agreement": mean(agree.astype(np.float64)),
    }


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of k successes in n trials (95 % by default)."""
    return wilson_p(k / n if n else 0.0, n, z)


def rate(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    v = np.asarray(values, np.float64)
    k, n = int(v.sum()), int(v.size)
    lo, hi = wilson(k, n)
    return {"rate": k / n if n else 0.0, "k": k, "n": n, "lo": lo, "hi": hi}


def clustered_rate(
    values: Sequence[float] | np.ndarray, cluster: Int[np.ndarray, " E"], stratum: Int[np.ndarray, " E"] | None = None
) -> dict:
    """The rate (the mean of the strata's rates) with a Wilson 95 % interval at the clusters' effective sample size.

    Episodes of one cluster (a grid layout) are not independent: the variance of a stratum's rate is estimated
    from its cluster means, s^2 / C (C clusters; the sandwich estimator for equal cluster sizes), the average's is
    the sum of the strata's over (number of strata)^2, and n_eff = p (1 - p) / variance, kept within [clusters,
    episodes]. A rate of 0 or 1 says nothing about how clusters differ, so it takes the clusters as its n_eff.
    With one episode per cluster this is Wilson on n - 1 .. n episodes.
    """
    v = np.asarray(values, np.float64)
    cluster = np.asarray(cluster)
    stratum = np.zeros(v.size, np.int64) if stratum is None else np.asarray(stratum)
    rates, variances, clusters = [], [], 0
    for s in np.unique(stratum):
        sel = stratum == s
        ids = np.unique(cluster[sel])
        means = np.array([v[sel & (cluster == c)].mean() for c in ids])
        rates.append(v[sel].mean())
        variances.append(means.var(ddof=1) / ids.size if ids.size > 1 else 0.0)
        clusters += ids.size
    p = float(np.mean(rates))
    var = float(np.sum(variances)) / len(rates) ** 2
    n = int(v.size)
    if p in (0.0, 1.0):
        n_eff = float(clusters)
    else:
        n_eff = float(np.clip(p * (1 - p) / var, clusters, n)) if var > 0 else float(n)
    lo, hi = wilson_p(p, n_eff)
    return {"rate": p, "k": int(v.sum()), "n": n, "lo": lo, "hi": hi, "n_eff": n_eff, "clusters": clusters}


def wilson_p(p: float, n: float, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of an observed rate `p` over `n` (possibly effective, non-integer) trials."""
    if n <= 0:
        return 0.0, 1.0
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


CLUSTERED_VARIANTS = ("grid",)  # fixed layouts: repeats of a layout are not independent draws


def aggregate(
    task: Int[np.ndarray, " E"],
    variant: Int[np.ndarray, " E"],
    metrics: Mapping[str, np.ndarray],
    layout: Int[np.ndarray, " E"] | None = None,
) -> dict[str, dict[str, dict[str, dict]]]:
    """{variant name: {task name | "average": {metric: {rate, k, n, lo, hi[, n_eff, clusters]}}}} for the episode
    metrics and, where `metrics` has them, the funnel's.

    "average" holds the mean of the task rates. Its interval, and the tasks', is Wilson's on the episodes for the
    random and held-out variants, whose every episode draws a new layout; on the grid, with `layout` (the grid
    episode id of each episode), it is clustered by layout (`clustered_rate`), as the repeats of a layout differ
    only in the policy's noise.
    """
    task, variant = np.asarray(task), np.asarray(variant)
    names = [m for m in (*EPISODE_METRICS, *FUNNEL_METRICS) if m in metrics]
    out: dict[str, dict[str, dict[str, dict]]] = {}
    for v in sorted(set(variant.tolist())):
        rows: dict[str, dict[str, dict]] = {}
        in_v = variant == v
        clustered = layout is not None and VARIANT_NAMES[v] in CLUSTERED_VARIANTS
        for t in sorted(set(task[in_v].tolist())):
            sel = in_v & (task == t)
            rows[T.TASKS[t].name] = {
                m: clustered_rate(metrics[m][sel], np.asarray(layout)[sel]) if clustered else rate(metrics[m][sel])
                for m in names
            }
        avg = {}
        for m in names:
            if clustered:
                avg[m] = clustered_rate(metrics[m][in_v], np.asarray(layout)[in_v], task[in_v])
            else:
                pooled = rate(metrics[m][in_v])
                pooled["rate"] = float(np.mean([rows[name][m]["rate"] for name in rows]))
                avg[m] = pooled
        rows["average"] = avg
        out[VARIANT_NAMES[v]] = rows
    return out


def paired_difference(
    a: Sequence[Mapping], b: Sequence[Mapping], variant: str, metric: str = "success", z: float = 1.959964
) -> dict | None:
    """Policy a's average `metric` minus policy b's, over the same episodes, with a 95 % interval of the difference.

    Both policies meet the same layouts (an episode's key is its variant, task, episode and repeat:
    evals/closed_loop.py), so the difference is paired: per task the mean of the per-episode differences, averaged
    over tasks (the AVG row's difference), its variance from cluster means of the differences, stratified by task: a
    cluster is a grid layout (its repeats differ only in the policies' noise) or, where every episode draws its own
    layout, one episode. The pairing removes the layouts' own difficulty from the comparison, so this interval is
    narrower than the two policies' intervals side by side. `a`, `b`: episode rows (`episodes.jsonl`: variant, task,
    episode, repeat, the metric). None when either has no episode of the variant or their episodes differ.
    """
    rows = []
    for side in (a, b):
        rows.append({(r["task"], r["episode"], r["repeat"]): float(r[metric]) for r in side if r["variant"] == variant})
    if not rows[0] or rows[0].keys() != rows[1].keys():
        return None
    clustered = variant in CLUSTERED_VARIANTS
    means, variances, clusters = [], [], 0
    for task in sorted({k[0] for k in rows[0]}):
        by_cluster: dict[tuple, list[float]] = {}
        for k in rows[0]:
            if k[0] == task:
                by_cluster.setdefault(k[1] if clustered else k[1:], []).append(rows[0][k] - rows[1][k])
        d = np.array([np.mean(v) for v in by_cluster.values()])
        means.append(float(np.mean([x for v in by_cluster.values() for x in v])))
        variances.append(float(d.var(ddof=1)) / d.size if d.size > 1 else 0.0)
        clusters += d.size
    diff = float(np.mean(means))
    half = z * math.sqrt(sum(variances)) / len(means)
    return {"diff": diff, "lo": diff - half, "hi": diff + half, "pairs": len(rows[0]), "clusters": clusters}


HEADLINE_VARIANTS = ("random", "held_out")  # new layouts every episode: each variant one equal share


def headline(table: Mapping[str, Mapping], metric: str = "success") -> dict | None:
    """The equal-weight mean of the random and held-out variants' averages (whichever were run), with a Wilson
    interval at the effective size of the two averages' summed variances; None when neither was run."""
    parts = [table[v]["average"][metric] for v in HEADLINE_VARIANTS if v in table]
    if not parts:
        return None
    p = float(np.mean([r["rate"] for r in parts]))
    var = sum(r["rate"] * (1 - r["rate"]) / max(r["n"], 1) for r in parts) / len(parts) ** 2
    n = sum(r["n"] for r in parts)
    n_eff = float(np.clip(p * (1 - p) / var, 1, n)) if var > 0 and 0 < p < 1 else float(n)
    lo, hi = wilson_p(p, n_eff)
    variants = [v for v in HEADLINE_VARIANTS if v in table]
    return {"rate": p, "n": n, "n_eff": n_eff, "lo": lo, "hi": hi, "variants": variants}


def mean_by_task(
    task: Int[np.ndarray, " E"], variant: Int[np.ndarray, " E"], values: Mapping[str, np.ndarray]
) -> dict[str, dict[str, dict[str, float]]]:
    """{variant: {task | "average": {name: mean over the episodes}}} of per-episode values (the expert agreement);
    the average is the mean of the task means."""
    task, variant = np.asarray(task), np.asarray(variant)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for v in sorted(set(variant.tolist())):
        in_v = variant == v
        rows = {
            T.TASKS[t].name: {k: float(np.mean(x[in_v & (task == t)])) for k, x in values.items()}
            for t in sorted(set(task[in_v].tolist()))
        }
        rows["average"] = {k: float(np.mean([r[k] for r in rows.values()])) for k in values}
        out[VARIANT_NAMES[v]] = rows
    return out


def mean_jerk(actions: Float[np.ndarray, "E T A"], horizon: Int[np.ndarray, " E"]) -> Float[np.ndarray, " A"]:
    """Mean |third difference| of each action dimension over the executed steps of every episode."""
    out = []
    for a, h in zip(np.asarray(actions), np.asarray(horizon), strict=True):
        if h >= 4:
            out.append(np.abs(np.diff(a[:h], n=3, axis=0)).mean(axis=0))
    return np.mean(out, axis=0) if out else np.zeros(np.asarray(actions).shape[-1])
