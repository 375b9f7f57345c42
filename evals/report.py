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
from vipra_jax.registry.tasks import TASKS as TASK_REGISTRY  # noqa: E402

# The paper's names, in the paper's row order (the task registry's `label`, `report_order`).
TASK_LABELS = {t.name: t.label for t in sorted(TASK_REGISTRY, key=lambda t: t.report_order)}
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


FUNNEL_COLUMNS = (("reach", "reach"), ("grasp", "grasp"), ("lift", "lift"), ("carry", "carry"), ("success", "success"))


def funnel_table(columns: Mapping[str, Mapping], variant: str = "grid") -> str:
    """Per task and policy, the share of episodes (%) that passed each funnel stage (`evals.scoring.funnel`): the
    stage where a row's share drops is where that policy fails."""
    columns = {
        label: s["table"][variant]
        for label, s in columns.items()
        if variant in s["table"] and "funnel_reach" in s["table"][variant]["average"]
    }
    if not columns:
        return f"(no funnel for the {variant} variant)\n"
    tasks = _task_order(next(iter(columns.values())))
    lines = ["| task | policy | " + " | ".join(t for _, t in FUNNEL_COLUMNS) + " |", "|---|---|" + "---|" * 5]
    for task in [*tasks, "average"]:
        for label, rows in columns.items():
            if task not in rows:
                continue
            cells = [f"{100 * rows[task][f'funnel_{k}']['rate']:.1f}" for k, _ in FUNNEL_COLUMNS]
            name = "AVG" if task == "average" else TASK_LABELS.get(task, task)
            lines.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def expert_table(columns: Mapping[str, Mapping], variant: str = "grid") -> str:
    """Per task and policy: the executed first action against the scripted expert's in the same state."""
    columns = {
        label: s["expert_agreement"][variant]
        for label, s in columns.items()
        if variant in s.get("expert_agreement", {})
    }
    if not columns:
        return f"(no expert comparison for the {variant} variant: eval.expert_actions was off)\n"
    tasks = _task_order(next(iter(columns.values())))
    head = (
        "| task | policy | translation error (m) | rotation error (rad) | gripper agrees (%) |\n|---|---|---|---|---|"
    )
    lines = [head]
    for task in [*tasks, "average"]:
        for label, rows in columns.items():
            if task in rows:
                r = rows[task]
                name = "AVG" if task == "average" else TASK_LABELS.get(task, task)
                lines.append(
                    f"| {name} | {label} | {r['expert_pos_error']:.4f} | {r['expert_rot_error']:.4f} | "
                    f"{100 * r['expert_gripper_agreement']:.1f} |"
                )
    return "\n".join(lines) + "\n"


def headline_line(columns: Mapping[str, Mapping]) -> str:
    """The equal-weight random/held-out headline of each policy (`evals.scoring.headline`), where it exists."""
    parts = [
        f"{label} {100 * h['rate']:.1f} [{100 * h['lo']:.0f}–{100 * h['hi']:.0f}]"
        for label, s in columns.items()
        if (h := s.get("headline"))
    ]
    if not parts:
        return ""
    variants = next(s["headline"]["variants"] for s in columns.values() if s.get("headline"))
    return f"Headline success ({' and '.join(variants)}, equal weight, 95 %): " + ", ".join(parts) + ".\n"


def budget_rows(curves: Mapping[str, Mapping[int, Mapping]], variant: str) -> list[dict]:
    """[{policy, steps, rate, lo, hi}] of the variant's average success, from {policy: {train steps: summary}}."""
    rows = []
    for label, by_step in curves.items():
        for steps in sorted(by_step):
            table = by_step[steps]["table"]
            if variant in table:
                r = table[variant]["average"]["success"]
                rows.append({"policy": label, "steps": steps, "rate": r["rate"], "lo": r["lo"], "hi": r["hi"]})
    return rows


def budget_table(curves: Mapping[str, Mapping[int, Mapping]], variants: Sequence[str]) -> str:
    """Success (%, 95 %) against finetune steps: a row per step, a column per policy, a block per variant."""
    parts = []
    for v in variants:
        rows = budget_rows(curves, v)
        if not rows:
            continue
        labels = list(dict.fromkeys(r["policy"] for r in rows))
        steps = sorted({r["steps"] for r in rows})
        cell = {(r["policy"], r["steps"]): _cell(r, True) for r in rows}
        lines = [f"### {v}\n", "| finetune steps | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
        lines += [f"| {s} | " + " | ".join(cell.get((p, s), "–") for p in labels) + " |" for s in steps]
        parts.append("\n".join(lines) + "\n")
    return "\n".join(parts)


def budget_figure(path: str | os.PathLike[str], curves: Mapping[str, Mapping[int, Mapping]], variants: Sequence[str]):
    """Average success against finetune steps, one line per policy with its 95 % interval as a band, a panel per
    variant."""
    variants = [v for v in variants if budget_rows(curves, v)]
    fig, axes = plt.subplots(1, max(1, len(variants)), figsize=(5 * max(1, len(variants)), 3.8), squeeze=False)
    for ax, v in zip(axes[0], variants, strict=False):
        rows = budget_rows(curves, v)
        for label in dict.fromkeys(r["policy"] for r in rows):
            mine = [r for r in rows if r["policy"] == label]
            x = [r["steps"] for r in mine]
            ax.plot(x, [100 * r["rate"] for r in mine], marker="o", label=label)
            ax.fill_between(x, [100 * r["lo"] for r in mine], [100 * r["hi"] for r in mine], alpha=0.2)
        ax.set_xticks(sorted({r["steps"] for r in rows}))
        ax.set_xlabel("finetune steps")
        ax.set_ylabel("average success (%)")
        ax.set_title(f"{v} (95 % intervals)", fontsize=10)
        ax.set_ylim(0, 100)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)
