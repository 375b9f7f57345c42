"""report.html: a `report` (or `ablations`) artifact as one self-contained page to open in a browser.

    python -m evals.report_html [REPORT-ID] [--store DIR] [--out FILE]

The page holds, with nothing fetched from elsewhere: the tables of the report's data (`report.json`: one summary
per policy column, see `stages/evaluate.py`) with Wilson 95 % intervals, success and grasp bars per task with
those intervals as whiskers, the training curves of every training stage upstream of the evaluations (each
artifact's `metrics.jsonl`), the latent action model's code usage (`codes.json`), the evaluations' montages as
H.264 video (`montage.mp4`, embedded as data URIs), the report's figures and its Markdown as written.

Tables are rendered from the data's structure, never from row or column names: a policy column, a task or an
episode metric added to the summaries shows up as a column or row, and any other part of the data (a mapping, a
list, scalars) gets a table of its own. `gather` reads the store; `render` is a pure function of what it read.
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from evals.report import ACTION_NAMES, TABLE_METRICS, TASK_LABELS
from vipra_jax.artifacts import Artifact, ArtifactError, Store
from vipra_jax.store_env import add_store_arg, command_prog

HANDLED = ("table", "policy", "jerk")  # summary keys with a section of their own
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")


@dataclass
class Curve:
    """One training artifact's log: its rows, and the report columns whose policies it is upstream of."""

    artifact: str  # stage/id
    used_by: list[str]
    rows: list[dict]


@dataclass
class ReportPage:
    report: str  # stage/id of the report artifact
    data: dict  # report.json: {column label: summary, ...} (and whatever else the report stage adds)
    markdown: str = ""
    montages: dict[str, bytes] = field(default_factory=dict)  # column label -> mp4
    curves: list[Curve] = field(default_factory=list)
    codes: list[tuple[str, dict]] = field(default_factory=list)  # (latent stage/id, codes.json)
    figures: dict[str, bytes] = field(default_factory=dict)  # file name -> png
    gaps: list[dict] = field(default_factory=list)  # gaps.json: two policies' differences, paired over the layouts


# ---------------------------------------------------------------------------------------------- reading
def _ancestors(art: Artifact, index: Mapping[str, Artifact]) -> list[Artifact]:
    """Every artifact upstream of `art` (inputs of inputs), nearest first, each once."""
    out, seen, todo = [], set(), list(art.inputs.values())
    while todo:
        i = todo.pop(0)
        if i in seen or i not in index:
            continue
        seen.add(i)
        out.append(index[i])
        todo += list(index[i].inputs.values())
    return out


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def gather(store: Store, report: Artifact) -> ReportPage:
    """What the page shows, read from the report artifact and the artifacts upstream of it."""

    def named(ext: str) -> str | None:  # report.json / ablations.json: the stage's own, else the first other one
        own = f"{report.stage}{ext}"
        rest = (f for f in report.files if f.endswith(ext) and f != "gaps.json")
        return own if own in report.files else next(rest, None)

    data_file, md = named(".json"), named(".md")
    if data_file is None:
        raise ArtifactError(f"{report.stage}/{report.id}: no .json data file to render (it has {report.files})")
    page = ReportPage(f"{report.stage}/{report.id}", json.loads(report.file(data_file).read_text()))
    page.markdown = report.file(md).read_text() if md else ""
    page.figures = {f: report.file(f).read_bytes() for f in report.files if f.endswith(".png")}
    if "gaps.json" in report.files:
        page.gaps = json.loads(report.file("gaps.json").read_text())
    index = {a.id: a for a in store.list()}
    free = dict(_summaries(page.data))  # columns not yet matched to an evaluation
    users: dict[str, list[str]] = {}  # artifact id -> the columns it is upstream of
    for eval_id in report.inputs.values():
        ev = index.get(eval_id)
        if ev is None or "summary.json" not in ev.files:
            continue
        # the column whose data holds this evaluation's summary as it is (the report copies it, maybe adding keys)
        summary = json.loads(ev.file("summary.json").read_text())
        label = next((k for k, s in free.items() if all(s.get(f) == v for f, v in summary.items())), None)
        label = ev.id if label is None else label
        free.pop(label, None)
        if "montage.mp4" in ev.files:
            page.montages[label] = ev.file("montage.mp4").read_bytes()
        for a in _ancestors(ev, index):
            users.setdefault(a.id, []).append(label)
    order = {label: i for i, label in enumerate(page.data)}  # the montages in the data's column order
    page.montages = dict(sorted(page.montages.items(), key=lambda kv: order.get(kv[0], len(order))))
    for a in sorted((index[i] for i in users), key=lambda a: (a.manifest["created"], a.stage, a.id)):
        if "metrics.jsonl" in a.files:
            page.curves.append(Curve(f"{a.stage}/{a.id}", users[a.id], _jsonl(a.file("metrics.jsonl"))))
        if "codes.json" in a.files:
            page.codes.append((f"{a.stage}/{a.id}", json.loads(a.file("codes.json").read_text())))
    return page


# ---------------------------------------------------------------------------------------------- values
def _summaries(data: Mapping) -> dict[str, dict]:
    """The parts of the report's data that are evaluation summaries (they hold a per-variant `table`)."""
    return {k: v for k, v in data.items() if isinstance(v, Mapping) and isinstance(v.get("table"), Mapping)}


def _is_interval(v) -> bool:
    return isinstance(v, Mapping) and {"rate", "lo", "hi"} <= set(v)


def _is_scalar(v) -> bool:
    return v is None or isinstance(v, str | int | float | bool)


def _fmt(v) -> str:
    """A cell: a rate with its interval as a percentage, a number to 4 significant digits, else the text."""
    if _is_interval(v):
        return f"{100 * v['rate']:.1f} [{100 * v['lo']:.0f}–{100 * v['hi']:.0f}]"
    if isinstance(v, bool) or v is None:
        return str(v).lower()
    if isinstance(v, float):
        return f"{v + 0.0:.4g}"  # + 0.0: -0.0 reads as 0
    if isinstance(v, int | str):
        return str(v)
    return json.dumps(v, sort_keys=True)


def _cell(v) -> str:
    title = f' title="{v["k"]}/{v["n"]} episodes"' if _is_interval(v) and {"k", "n"} <= set(v) else ""
    return f"<td{title}>{html.escape(_fmt(v))}</td>"


def _task_name(task: str) -> str:
    return "AVG" if task == "average" else TASK_LABELS.get(task, task)


def _rows_in_order(keys) -> list[str]:
    keys = list(dict.fromkeys(keys))
    known = [k for k in TASK_LABELS if k in keys]
    return known + [k for k in keys if k not in known and k != "average"] + (["average"] if "average" in keys else [])


def _table(head: Sequence[str], rows: Sequence[tuple[str, Sequence]], caption: str = "") -> str:
    cap = f"<caption>{html.escape(caption)}</caption>" if caption else ""
    th = "".join(f"<th>{html.escape(str(h))}</th>" for h in head)
    body = "".join(
        f"<tr><th>{html.escape(str(name))}</th>" + "".join(_cell(v) for v in vals) + "</tr>" for name, vals in rows
    )
    return f"<table>{cap}<thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def generic(obj, title: str = "", depth: int = 0) -> str:
    """Any JSON value as tables: a mapping of flat mappings is one table (rows: its keys; columns: the union of
    theirs), flat mappings and lists of scalars one row, lists of mappings one row each, deeper data a heading per
    key."""
    head = f"<h{min(6, 3 + depth)}>{html.escape(title)}</h{min(6, 3 + depth)}>" if title else ""
    if _is_scalar(obj) or _is_interval(obj):
        return head + f"<p>{html.escape(_fmt(obj))}</p>"
    if isinstance(obj, Mapping):
        if obj and all(_is_scalar(v) or _is_interval(v) for v in obj.values()):
            return head + _table(["", *obj], [("", list(obj.values()))])
        flat = all(
            isinstance(v, Mapping) and all(_is_scalar(x) or _is_interval(x) for x in v.values()) for v in obj.values()
        )
        if obj and flat:
            cols = list(dict.fromkeys(k for v in obj.values() for k in v))
            return head + _table(["", *cols], [(k, [v.get(c, "–") for c in cols]) for k, v in obj.items()])
        return head + "".join(generic(v, str(k), depth + 1) for k, v in obj.items())
    if isinstance(obj, Sequence):
        if all(_is_scalar(v) for v in obj):
            return head + _table(["", *range(len(obj))], [("", list(obj))])
        if all(isinstance(v, Mapping) for v in obj):
            return head + generic({str(i): v for i, v in enumerate(obj)}, "", depth)
    return head + f"<pre>{html.escape(json.dumps(obj, indent=1))}</pre>"


# ---------------------------------------------------------------------------------------------- figures (SVG)
def _svg(w: int, h: int, body: str, label: str) -> str:
    attrs = f'xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" role="img"'
    return f'<svg {attrs} aria-label="{html.escape(label)}">{body}</svg>'


def _text(x, y, s, size=11, anchor="middle", rotate=None) -> str:
    rot = f' transform="rotate({rotate} {x:.1f} {y:.1f})"' if rotate is not None else ""
    return f'<text x="{x:.1f}" y="{y:.1f}" font-size="{size}" text-anchor="{anchor}"{rot}>{html.escape(str(s))}</text>'


def rate_bars(variant_rows: Mapping[str, Mapping], metric: str, title: str) -> str:
    """Grouped bars: one group per task (and AVG), one bar per column, the Wilson 95 % interval as a whisker."""
    labels = list(variant_rows)
    tasks = _rows_in_order(t for rows in variant_rows.values() for t in rows)
    w_bar, left, top, ph = 14, 40, 24, 160
    gap = max(18, 84 - w_bar * len(labels))  # room for the task's name under its group
    group = w_bar * len(labels) + gap
    w = max(left + group * len(tasks) + 10, 300)
    per_row = max(1, (w - left) // 120)  # legend entries a row
    h = top + ph + 40 + 16 * math.ceil(len(labels) / per_row)
    y = lambda r: top + ph * (1 - r)  # noqa: E731 (a rate in [0, 1] to a pixel row)
    parts = [_text(w / 2, 14, title, 12)]
    for pct in (0, 25, 50, 75, 100):
        parts.append(f'<line x1="{left}" x2="{w - 10}" y1="{y(pct / 100):.1f}" y2="{y(pct / 100):.1f}" stroke="#ddd"/>')
        parts.append(_text(left - 4, y(pct / 100) + 4, pct, 10, "end"))
    for ti, task in enumerate(tasks):
        x0 = left + ti * group + gap / 2
        for li, label in enumerate(labels):
            r = variant_rows[label].get(task, {}).get(metric)
            if not _is_interval(r):
                continue
            x = x0 + li * w_bar
            colour = PALETTE[li % len(PALETTE)]
            parts.append(
                f'<rect x="{x:.1f}" y="{y(r["rate"]):.1f}" width="{w_bar - 2}" height="{ph * r["rate"]:.1f}" '
                f'fill="{colour}"><title>{html.escape(f"{label} {_task_name(task)}: {_fmt(r)} %")}</title></rect>'
            )
            cx = x + (w_bar - 2) / 2
            parts.append(
                f'<line x1="{cx:.1f}" x2="{cx:.1f}" y1="{y(r["lo"]):.1f}" y2="{y(r["hi"]):.1f}" stroke="#000"/>'
            )
        parts.append(_text(x0 + w_bar * len(labels) / 2, top + ph + 14, _task_name(task), 10))
    for li, label in enumerate(labels):
        lx, ly = left + (li % per_row) * 120, top + ph + 32 + 16 * (li // per_row)
        parts.append(f'<rect x="{lx}" y="{ly - 9}" width="10" height="10" fill="{PALETTE[li % len(PALETTE)]}"/>')
        parts.append(_text(lx + 14, ly, label, 11, "start"))
    return _svg(w, h, "".join(parts), title)


def line_chart(series: Mapping[str, Sequence[tuple[float, float]]], title: str, w: int = 300, h: int = 170) -> str:
    """Lines of (step, value) points, a log scale where every value is positive and they span over 30x."""
    pts = [(x, v) for s in series.values() for x, v in s if math.isfinite(v)]
    if not pts:
        return ""
    xs, vs = [p[0] for p in pts], [p[1] for p in pts]
    log = min(vs) > 0 and max(vs) / min(vs) > 30
    f = math.log10 if log else (lambda v: v)
    lo, hi = f(min(vs)), f(max(vs))
    hi = hi if hi > lo else lo + 1
    x0, x1 = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
    left, top, pw, ph = 48, 20, w - 58, h - 44
    px = lambda x: left + pw * (x - x0) / (x1 - x0)  # noqa: E731
    py = lambda v: top + ph * (1 - (f(v) - lo) / (hi - lo))  # noqa: E731
    parts = [_text(w / 2, 13, title + (" (log)" if log else ""), 11)]
    parts.append(f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#ccc"/>')
    for v in (min(vs), max(vs)):
        parts.append(_text(left - 3, py(v) + 4, f"{v:.3g}", 9, "end"))
    parts.append(_text(left, top + ph + 13, f"{x0:g}", 9, "start"))
    parts.append(_text(left + pw, top + ph + 13, f"{x1:g}", 9, "end"))
    parts.append(_text(left + pw / 2, top + ph + 13, "step", 9))
    for i, (name, s) in enumerate(series.items()):
        good = [(x, v) for x, v in s if math.isfinite(v)]
        d = " ".join(f"{px(x):.1f},{py(v):.1f}" for x, v in good)
        colour = PALETTE[i % len(PALETTE)]
        parts.append(
            f'<polyline points="{d}" fill="none" stroke="{colour}" stroke-width="1.4">'
            f"<title>{html.escape(name)}</title></polyline>"
        )
        if len(series) > 1:
            parts.append(
                _text(left + 4, top + 12 + 11 * i, name, 9, "start").replace("<text", f'<text fill="{colour}"', 1)
            )
    return _svg(w, h, "".join(parts), title)


def code_bars(counts: Sequence[int], title: str) -> str:
    """How often each latent code was used (one bar per code)."""
    k, total = len(counts), max(1, sum(counts))
    bw = max(3, min(24, 600 // max(1, k)))
    left, top, ph = 40, 20, 120
    w, h = left + bw * k + 10, top + ph + 30
    peak = max(max(counts), 1) / total
    parts = [_text(w / 2, 13, title, 11)]
    for i, c in enumerate(counts):
        bh = ph * (c / total) / peak
        parts.append(
            f'<rect x="{left + i * bw}" y="{top + ph - bh:.1f}" width="{bw - 1}" height="{bh:.1f}" fill="{PALETTE[0]}">'
            f"<title>code {i}: {c} ({100 * c / total:.1f} %)</title></rect>"
        )
    parts.append(_text(left - 3, top + 8, f"{100 * peak:.0f}%", 9, "end"))
    parts.append(_text(left - 3, top + ph, "0", 9, "end"))
    parts.append(_text(left + bw * k / 2, top + ph + 14, f"code (0–{k - 1})", 9))
    return _svg(w, h, "".join(parts), title)


# ---------------------------------------------------------------------------------------------- the page
CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 24px; color: #222; max-width: 1400px; }
table { border-collapse: collapse; margin: 8px 0 16px; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
thead th { background: #f3f3f3; } tbody th { text-align: left; font-weight: 600; }
caption { text-align: left; font-weight: 600; padding: 4px 0; }
.grid { display: flex; flex-wrap: wrap; gap: 12px; align-items: flex-start; }
figure { margin: 0; } figcaption { font-size: 12px; color: #555; }
video { image-rendering: pixelated; border: 1px solid #ccc; min-width: 384px; max-width: 100%; }
code { background: #f3f3f3; padding: 0 3px; } pre { background: #f7f7f7; padding: 8px; overflow-x: auto; }
"""


def _comparison(summaries: Mapping[str, Mapping]) -> str:
    """Per variant: for each interval metric in the rows, a table (rows: tasks; columns: policy columns); the
    report's headline metrics (success, grasp) open, the others folded."""
    variants = list(dict.fromkeys(v for s in summaries.values() for v in s["table"]))
    headline = [m for m, _ in TABLE_METRICS]
    out = []
    for v in variants:
        cols = {label: s["table"][v] for label, s in summaries.items() if v in s["table"]}
        tasks = _rows_in_order(t for rows in cols.values() for t in rows)
        metrics = list(
            dict.fromkeys(m for rows in cols.values() for r in rows.values() for m, x in r.items() if _is_interval(x))
        )
        metrics = [m for m in headline if m in metrics] + [m for m in metrics if m not in headline]
        out.append(f"<h3>{html.escape(v)}</h3><div class='grid'>")
        for m in metrics:
            if m in headline:
                out.append(rate_bars(cols, m, f"{m} rate (%), {v}: 95 % intervals"))
        out.append("</div><div class='grid'>")
        folded = []
        for m in metrics:
            t = _table(
                ["task", *cols],
                [(_task_name(t), [cols[c].get(t, {}).get(m, "–") for c in cols]) for t in tasks],
                f"{m} (%, Wilson 95 %)",
            )
            (out if m in headline else folded).append(t)
        out.append("</div>")
        if folded:
            out.append(f"<details><summary>the other episode metrics ({v})</summary><div class='grid'>")
            out += folded
            out.append("</div></details>")
    return "".join(out)


def _policies(summaries: Mapping[str, Mapping]) -> str:
    """The columns' policies and run counts (every scalar of the summary and of its `policy`), the mean jerk."""
    rows = {}
    for label, s in summaries.items():
        row = {k: v for k, v in s.items() if _is_scalar(v) and k not in HANDLED}
        row.update({k: v for k, v in s.get("policy", {}).items() if _is_scalar(v)})
        rows[label] = row
    out = generic(rows, "policies") if any(rows.values()) else ""
    jerk = {label: s["jerk"] for label, s in summaries.items() if isinstance(s.get("jerk"), list)}
    if jerk:
        n = max(len(j) for j in jerk.values())
        names = list(ACTION_NAMES) if n == len(ACTION_NAMES) else [str(i) for i in range(n)]
        out += _table(["policy", *names], list(jerk.items()), "mean |jerk| per action dimension")
    for label, s in summaries.items():  # anything else a summary carries
        extra = {k: v for k, v in s.items() if k not in HANDLED and not _is_scalar(v)}
        if extra:
            out += generic(extra, f"{label}: more")
    return out


def _curves(curves: Sequence[Curve]) -> str:
    out = []
    for c in curves:
        keys = list(
            dict.fromkeys(
                k
                for r in c.rows
                for k, v in r.items()
                if k != "step" and isinstance(v, int | float) and not isinstance(v, bool)
            )
        )
        losses = [k for k in keys if "loss" in k] or keys
        others = [k for k in keys if k not in losses]

        def chart(k, c=c):
            pts = [(r["step"], float(r[k])) for r in c.rows if isinstance(r.get(k), int | float) and "step" in r]
            return line_chart({k: pts}, k)

        out.append(
            f"<h3>{html.escape(c.artifact)}</h3><p>{len(c.rows)} logged steps; upstream of "
            f"{html.escape(', '.join(c.used_by))}</p><div class='grid'>" + "".join(chart(k) for k in losses) + "</div>"
        )
        if others:
            out.append("<details><summary>the other logged values</summary><div class='grid'>")
            out.append("".join(chart(k) for k in others) + "</div></details>")
    return "".join(out) or "<p>(no training logs upstream of these evaluations)</p>"


def _codes(codes: Sequence[tuple[str, dict]]) -> str:
    out = []
    for name, stats in codes:
        out.append(f"<h3>{html.escape(name)}</h3><div class='grid'>")
        if isinstance(stats.get("counts"), list):
            out.append(code_bars(stats["counts"], f"code usage over {stats.get('clips', '?')} clips"))
        scalars = {k: v for k, v in stats.items() if _is_scalar(v)}
        out.append(_table(["statistic", "value"], [(k, [v]) for k, v in scalars.items()]) + "</div>")
        rest = {k: v for k, v in stats.items() if not _is_scalar(v) and k != "counts"}
        if rest:
            out.append("<details><summary>per token position</summary>" + generic(rest) + "</details>")
    return "".join(out) or "<p>(no latent action model upstream of these evaluations)</p>"


def _media(page: ReportPage) -> str:
    out = []
    for label, mp4 in page.montages.items():
        src = "data:video/mp4;base64," + base64.b64encode(mp4).decode()
        out.append(
            f"<figure><video controls muted loop playsinline preload='auto' src='{src}'></video>"
            f"<figcaption>{html.escape(label)}: recorded episodes, the outcome on each tile</figcaption></figure>"
        )
    for name, png in page.figures.items():
        src = "data:image/png;base64," + base64.b64encode(png).decode()
        out.append(
            f"<figure><img src='{src}' alt='{html.escape(name)}' width='900'>"
            f"<figcaption>{html.escape(name)}</figcaption></figure>"
        )
    return "<div class='grid'>" + "".join(out) + "</div>" if out else "<p>(no montages recorded)</p>"


def _gaps(gaps: Sequence[dict]) -> str:
    """Each pair's difference in average success per variant: the two intervals side by side, then paired."""
    rows = []
    for g in gaps:
        p = g.get("paired")
        paired = "–" if p is None else f"[{100 * p['lo']:+.1f}, {100 * p['hi']:+.1f}]"
        verdict = "–" if p is None else ("excludes 0" if p["lo"] > 0 or p["hi"] < 0 else "includes 0")
        side = "apart" if g["intervals_apart"] else "overlap"
        rows.append((f"{g['a']} − {g['b']}", [g["variant"], f"{g['points']:+.1f}", side, paired, verdict]))
    head = ["difference", "variant", "points", "intervals side by side", "paired 95 %", "paired"]
    caption = "average success; paired over the same episodes (scoring.paired_difference)"
    return _table(head, rows, caption)


def render(page: ReportPage) -> str:
    """The whole page as one HTML string (scripts: none; media: data URIs)."""
    summaries = _summaries(page.data)
    others = {k: v for k, v in page.data.items() if k not in summaries}
    sections = [
        ("Success and grasp rates", _comparison(summaries) if summaries else "<p>(no evaluation summaries)</p>"),
        *([("Differences", _gaps(page.gaps))] if page.gaps else []),
        ("Policies", _policies(summaries)),
        *([("More of the report's data", generic(others))] if others else []),
        ("Montages and figures", _media(page)),
        ("Training curves", _curves(page.curves)),
        ("Latent action codes", _codes(page.codes)),
    ]
    body = "".join(f"<section><h2>{html.escape(t)}</h2>{s}</section>" for t, s in sections)
    if page.markdown:
        body += f"<details><summary>the report as Markdown</summary><pre>{html.escape(page.markdown)}</pre></details>"
    title = html.escape(f"vipra-jax {page.report}")
    return (
        f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{title}</title>"
        f"<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<link rel='icon' href='data:,'><style>{CSS}</style></head>"
        f"<body><h1>{title}</h1>{body}</body></html>\n"
    )


def default_path(report: Artifact) -> Path:
    return Path("reports") / report.stage / report.id / "report.html"


def write_report_html(store: Store, report: Artifact, out: str | Path | None = None) -> Path:
    """Write the page for `report` (default `reports/<stage>/<id>/report.html`); returns its path."""
    path = Path(out) if out is not None else default_path(report)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(gather(store, report)))
    return path


def main(argv: Sequence[str] | None = None) -> int:
    from vipra_jax.store_env import store_from_arg  # noqa: PLC0415

    p = argparse.ArgumentParser(prog=command_prog("python -m evals.report_html"), description=__doc__.split("\n\n")[0])
    p.add_argument("id", nargs="?", default=None, help="report or ablations id (prefix); default: the newest report")
    add_store_arg(p)
    p.add_argument("--out", default=None, help="the page's path (default reports/<stage>/<id>/report.html)")
    args = p.parse_args(argv)
    try:  # an empty --store or $VIPRA_ARTIFACTS, a missing or damaged store: one line
        store = store_from_arg(args.store)
        art = store.find(args.id) if args.id else store.latest("report")
        print(write_report_html(store, art, args.out))
    except ArtifactError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
