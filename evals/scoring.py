"""SIMPLER's episode metrics from per-step records, and per-task aggregates with Wilson 95 % intervals.

Per episode (SIMPLER's evaluator and `evaluate()`), over its own horizon (60 steps; eggplant 120):
- success: the source on the target at the **final** step (SIMPLER's evaluator; the primary metric);
- first_success: on the target at any step (LAPA's loop breaks at the first success: more lenient);
- grasp: the source ever held between both fingers; consecutive_grasp: held for >= 5 consecutive steps;
- moved_correct / moved_wrong: at the final step, the source (the other object) has moved > 3 cm since the start
  and more than the other one (SIMPLER overwrites them every step, so its episode value is the last step's).
A task's rate is the mean over its episodes; the average row is the mean of the task rates (the paper's AVG).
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


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of k successes in n trials (95 % by default)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def rate(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    v = np.asarray(values, np.float64)
    k, n = int(v.sum()), int(v.size)
    lo, hi = wilson(k, n)
    return {"rate": k / n if n else 0.0, "k": k, "n": n, "lo": lo, "hi": hi}


def aggregate(
    task: Int[np.ndarray, " E"], variant: Int[np.ndarray, " E"], metrics: Mapping[str, np.ndarray]
) -> dict[str, dict[str, dict[str, dict]]]:
    """{variant name: {task name | "average": {metric: {rate, k, n, lo, hi}}}}.

    "average" holds the mean of the task rates (and, as its interval, the Wilson interval of the pooled episodes,
    which is what equal task sizes make it).
    """
    task, variant = np.asarray(task), np.asarray(variant)
    out: dict[str, dict[str, dict[str, dict]]] = {}
    for v in sorted(set(variant.tolist())):
        rows: dict[str, dict[str, dict]] = {}
        in_v = variant == v
        for t in sorted(set(task[in_v].tolist())):
            sel = in_v & (task == t)
            rows[T.TASKS[t].name] = {m: rate(metrics[m][sel]) for m in EPISODE_METRICS}
        avg = {}
        for m in EPISODE_METRICS:
            pooled = rate(metrics[m][in_v])
            pooled["rate"] = float(np.mean([rows[name][m]["rate"] for name in rows]))
            avg[m] = pooled
        rows["average"] = avg
        out[VARIANT_NAMES[v]] = rows
    return out


def mean_jerk(actions: Float[np.ndarray, "E T A"], horizon: Int[np.ndarray, " E"]) -> Float[np.ndarray, " A"]:
    """Mean |third difference| of each action dimension over the executed steps of every episode."""
    out = []
    for a, h in zip(np.asarray(actions), np.asarray(horizon), strict=True):
        if h >= 4:
            out.append(np.abs(np.diff(a[:h], n=3, axis=0)).mean(axis=0))
    return np.mean(out, axis=0) if out else np.zeros(np.asarray(actions).shape[-1])
