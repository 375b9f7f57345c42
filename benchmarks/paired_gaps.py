"""Paired differences between evaluations that met the same layouts, from their `episodes.jsonl`.

    python benchmarks/paired_gaps.py vipra=DIR_OR_FILE scratch=DIR_OR_FILE [more name=path ...] \
        --diff vipra-scratch [--diff ...] [--variants grid,held_out,random] [--metric success] [--out rows.jsonl]

Each `name=path` is an `eval` / `eval_*` artifact folder (its `episodes.jsonl`), a GPU pack's copy of one, or the
file itself, plain or gzipped (`*.jsonl.gz`: how `benchmarks/results/` keeps them). Each `--diff a-b` prints a's
average `metric` minus b's per variant, in points with the 95 % interval of `evals.scoring.paired_difference`
(stratified by task, clustered by grid layout), as one markdown table; `--out` appends one JSON row per cell. Pairs
whose evaluations do not share their episodes (another variant, seed or episode count) are named, not paired.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from evals import scoring  # noqa: E402


def episodes_file(path: Path) -> Path:
    """The episodes file a name=path argument means: the file itself, or the folder's episodes.jsonl[.gz]."""
    if path.is_dir():
        for name in ("episodes.jsonl", "episodes.jsonl.gz"):
            if (path / name).is_file():
                return path / name
        raise SystemExit(f"paired_gaps: {path}: no episodes.jsonl or episodes.jsonl.gz in this folder")
    if not path.is_file():
        raise SystemExit(f"paired_gaps: {path}: no such file or folder (expected an eval artifact's episodes.jsonl)")
    return path


def read_episodes(path: Path) -> list[dict]:
    """The rows of an episodes.jsonl (gzipped where its name ends in .gz); one line naming file and line if bad."""
    f = episodes_file(path)
    opener = gzip.open if f.suffix == ".gz" else open
    rows = []
    with opener(f, "rt") as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as e:
                raise SystemExit(f"paired_gaps: {f}:{n}: not a JSON line ({e.msg})") from None
            missing = [k for k in ("variant", "task", "episode", "repeat") if k not in row]
            if missing:
                raise SystemExit(f"paired_gaps: {f}:{n}: episode row lacks {', '.join(missing)}")
            rows.append(row)
    if not rows:
        raise SystemExit(f"paired_gaps: {f}: no episode rows")
    return rows


def _named(arg: str) -> tuple[str, Path]:
    name, sep, path = arg.partition("=")
    if not sep or not name or not path:
        raise SystemExit(f"paired_gaps: {arg!r}: expected name=path (an eval folder or its episodes.jsonl)")
    return name, Path(path)


def _pair(arg: str, names: set[str]) -> tuple[str, str]:
    # names may hold '-' themselves (lr3e-4): split at the first '-' that leaves two known names
    for i, c in enumerate(arg):
        if c == "-" and arg[:i] in names and arg[i + 1 :] in names:
            return arg[:i], arg[i + 1 :]
    raise SystemExit(f"paired_gaps: --diff {arg!r}: expected a-b with a and b among {', '.join(sorted(names))}")


def gaps(evals: dict[str, list[dict]], diffs: list[tuple[str, str]], variants: list[str], metric: str) -> list[dict]:
    """One row per (diff, variant): diff/lo/hi in points, pairs and clusters; `paired` false where not paired."""
    rows = []
    for a, b in diffs:
        for v in variants:
            have = [any(r["variant"] == v for r in evals[x]) for x in (a, b)]
            if not any(have):
                continue
            row = {"a": a, "b": b, "variant": v, "metric": metric}
            p = scoring.paired_difference(evals[a], evals[b], v, metric) if all(have) else None
            if p is None:
                row["paired"] = False
                row["why"] = (
                    f"{(a, b)[have.index(False)]} has no {v} episodes"
                    if not all(have)
                    else "the two evaluations' episodes differ (task, episode, repeat)"
                )
            else:
                row.update(paired=True, pairs=p["pairs"], clusters=p["clusters"])
                row.update({k: round(100 * p[k], 4) for k in ("diff", "lo", "hi")})
            rows.append(row)
    return rows


def markdown(rows: list[dict], variants: list[str]) -> str:
    seen = [v for v in variants if any(r["variant"] == v for r in rows)]
    lines = ["| difference | " + " | ".join(seen) + " |", "|---|" + "---|" * len(seen)]
    for a, b in dict.fromkeys((r["a"], r["b"]) for r in rows):
        cells = []
        for v in seen:
            r = next((r for r in rows if (r["a"], r["b"], r["variant"]) == (a, b, v)), None)
            if r is None:
                cells.append("–")
            elif not r["paired"]:
                cells.append(f"not paired: {r['why']}")
            else:
                bold = "**" if r["lo"] > 0 or r["hi"] < 0 else ""
                cell = f"{r['diff']:+.1f} [{r['lo']:+.1f}, {r['hi']:+.1f}]".replace("-", "−")
                cells.append(f"{bold}{cell}{bold}")
        lines.append(f"| {a} − {b} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("evals", nargs="+", help="name=path: an eval folder or its episodes.jsonl[.gz]")
    ap.add_argument("--diff", action="append", required=True, help="a-b: two of the names")
    ap.add_argument("--variants", default="grid,held_out,random")
    ap.add_argument("--metric", default="success")
    ap.add_argument("--out", help="append one JSON row per difference and variant to this JSONL file")
    args = ap.parse_args(argv)
    named = [_named(a) for a in args.evals]
    if len({n for n, _ in named}) != len(named):
        raise SystemExit("paired_gaps: a name is given twice")
    evals = {name: read_episodes(path) for name, path in named}
    diffs = [_pair(d, set(evals)) for d in args.diff]
    variants = [v for v in args.variants.split(",") if v]
    rows = gaps(evals, diffs, variants, args.metric)
    print(markdown(rows, variants), end="")
    if args.out:
        with open(args.out, "a") as f:
            f.writelines(json.dumps(r) + "\n" for r in rows)
    return rows


if __name__ == "__main__":
    main()
