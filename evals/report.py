"""Evaluation reports: Markdown tables shaped like the paper's Table 1, montage picks, the action-smoothness figure.

Inputs are the `summary.json` dicts of `eval` artifacts (see `stages/evaluate.py`): {"table": {variant: {task |
"average": {metric: {rate, k, n, lo, hi}}}}, "jerk": [7], "policy": {...}}. Pure functions; the figure writer is
the only one that touches disk.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from vipra_jax.envs import tasks as T  # noqa: E402

TASK_LABELS = {  # the paper's names
    "stack_cube": "StackG2Y",
    "carrot_on_plate": "Carrot2Plate",
    "spoon_on_towel": "Spoon2Cloth",
    "eggplant_in_basket": "Eggplant2Bask",
}
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
TABLE_METRICS = (("success", "Success"), ("grasp", "Grasp"))


def _cell(r: Mapping, intervals: bool) -> str:
    pct = f"{100 * r['rate']:.1f}"
    return f"{pct} [{100 * r['lo']:.0f}–{100 * r['hi']:.0f}]" if intervals else pct


def _task_order(rows: Mapping) -> list[str]:
    order = [name for name in TASK_LABELS if name in rows]
    return order + sorted(k for k in rows if k not in order and k != "average")


def comparison_table(
    columns: Mapping[str, Mapping], variant: str = "grid", intervals: bool = True, bold_best: bool = True
) -> str:
    """Rows: tasks and AVG; columns: policies; a success block then a grasp block (percent, Wilson 95 %)."""
    columns = {label: s["table"][variant] for label, s in columns.items() if variant in s["table"]}
    if not columns:
        return f"(no evaluation of the {variant} variant)\n"
    tasks = _task_order(next(iter(columns.values())))
    head = "| task | " + " | ".join(columns) + " |\n|---|" + "---|" * len(columns) + "\n"
    out = []
    for metric, title in TABLE_METRICS:
        lines = [f"| *{title} rates* |" + " |" * len(columns)]
        for task in [*tasks, "average"]:
            cells = [rows.get(task, {}).get(metric) for rows in columns.values()]
            rates = [c["rate"] for c in cells if c]
            best = max(rates) if rates and min(rates) < max(rates) else None  # no bold when all tie
            txt = []
            for c in cells:
                if c is None:
                    txt.append("–")
                    continue
                s = _cell(c, intervals)
                txt.append(f"**{s}**" if bold_best and len(columns) > 1 and c["rate"] == best else s)
            name = "AVG" if task == "average" else TASK_LABELS.get(task, task)
            lines.append(f"| {name} | " + " | ".join(txt) + " |")
        out.append("\n".join(lines))
    n = {label: rows["average"]["success"]["n"] for label, rows in columns.items()}
    foot = f"\nEpisodes per column ({variant} variant): " + ", ".join(f"{k} {v}" for k, v in n.items()) + ".\n"
    return head + "\n".join(out) + "\n" + foot


def policy_table(summary: Mapping) -> str:
    """Every variant and episode metric of one evaluation (percent, Wilson 95 %)."""
    metrics = ("success", "first_success", "grasp", "consecutive_grasp", "moved_correct", "moved_wrong")
    parts = []
    for variant, rows in summary["table"].items():
        parts.append(f"### {variant}\n")
        parts.append("| task | episodes | " + " | ".join(metrics) + " |")
        parts.append("|---|---|" + "---|" * len(metrics))
        for task in [*_task_order(rows), "average"]:
            r = rows[task]
            name = "AVG" if task == "average" else TASK_LABELS.get(task, task)
            parts.append(f"| {name} | {r['success']['n']} | " + " | ".join(_cell(r[m], True) for m in metrics) + " |")
        parts.append("")
    return "\n".join(parts) + "\n"


def pick_montage(success: Sequence[float], recorded: Sequence[int], limit: int) -> list[int]:
    """Recorded episodes for the montage: successes and failures alternately (half each where both exist)."""
    wins = [i for i in recorded if success[i] > 0]
    fails = [i for i in recorded if success[i] <= 0]
    out = []
    while len(out) < limit and (wins or fails):
        for pool in (wins, fails):
            if pool and len(out) < limit:
                out.append(pool.pop(0))
    return out


def smoothness_figure(
    path: str | os.PathLike[str],
    samples: Mapping[str, np.ndarray],
    jerk: Mapping[str, Sequence[float]],
    task: int | None = None,
) -> None:
    """Per-dimension action trajectories of one episode per policy, and the mean jerk per dimension (as the paper's
    smoothness figure: bins make steps, flow matching does not)."""
    fig, axes = plt.subplots(2, 4, figsize=(14, 5.5), constrained_layout=True)
    flat = axes.ravel()
    for d, name in enumerate(ACTION_NAMES):
        ax = flat[d]
        for label, a in samples.items():
            ax.plot(np.asarray(a)[:, d], label=label, lw=1.2)
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
    flat[0].legend(fontsize=7)
    ax = flat[7]
    width = 0.8 / max(1, len(jerk))
    for i, (label, j) in enumerate(jerk.items()):
        ax.bar(np.arange(7) + i * width, np.asarray(j), width, label=label)
    ax.set_xticks(np.arange(7) + 0.4 - width / 2, ACTION_NAMES, fontsize=7, rotation=45)
    ax.set_yscale("log")
    ax.set_title("mean |jerk| (3rd difference)", fontsize=9)
    ax.legend(fontsize=7)
    title = "executed actions" + (f", {T.TASKS[task].name}" if task is not None else "")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)
