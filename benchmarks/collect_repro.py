"""Does data collection repeat? The `videos` and `demos` artifacts of two builds compared file by file.

    python benchmarks/collect_repro.py run --dir DIR [--xla-flags "--xla_gpu_deterministic_ops=true"] \
        [--against STORE] [--out rows.jsonl] -- --preset small --seed 1 [collect overrides ...]
    python benchmarks/collect_repro.py compare A B [--out rows.jsonl]

`run` builds `stages.collect` into two fresh stores DIR/a and DIR/b at once (two processes on one machine, as a
lease's workers share a card; `--xla-flags` is appended to XLA_FLAGS for both), then compares them, and with
`--against` each against the artifact of the same id in an existing store (a chain's own collect, earlier on the
same machine). `compare` reads two stores, GPU packs or single manifests (`<stage>/<id>/manifest.json`, or a
`*.manifest.json` file as `benchmarks/results/` keeps them), e.g. one card's demos against another's. One row per
stage and pair: how many payload files are identical by sha256, whether the payload digests match, and the expert's
success rates on each side. On the CPU a collect repeats bit for bit (`make repro`); on a GPU this measures it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGES = ("videos", "demos")
COLLECT = (sys.executable, "-m", "stages.collect")


def manifests(path: Path, stages: Sequence[str] = STAGES) -> dict[str, dict]:
    """{stage: manifest} of the collect artifacts at `path`: a store or pack (`<stage>/<id>/manifest.json`, or
    under `store/`) holding one artifact a stage, or one manifest file. One line naming the path where it is not."""
    if path.is_file():
        try:
            m = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SystemExit(f"collect_repro: {path}: not a readable manifest ({e})") from None
        if not isinstance(m, dict) or m.get("stage") not in stages or "files" not in m:
            raise SystemExit(f"collect_repro: {path}: not a manifest of one of {', '.join(stages)}")
        return {m["stage"]: m}
    root = path / "store" if (path / "store").is_dir() else path
    if not root.is_dir():
        raise SystemExit(f"collect_repro: {path}: no such store, pack or manifest file")
    out = {}
    for stage in stages:
        found = sorted((root / stage).glob("*/manifest.json"))
        if len(found) > 1:
            ids = ", ".join(p.parent.name for p in found)
            raise SystemExit(f"collect_repro: {root / stage}: {len(found)} artifacts ({ids}); expected one")
        if found:
            out[stage] = json.loads(found[0].read_text())
    if not out:
        raise SystemExit(f"collect_repro: {root}: no {' or '.join(stages)} artifact")
    return out


def _success(m: Mapping) -> dict[str, float]:
    return {k.removeprefix("success/"): v for k, v in m.get("metrics", {}).items() if k.startswith("success/")}


def compare(a: Mapping, b: Mapping) -> dict:
    """One stage's two manifests: identical payload files by sha256, the digest, both sides' success rates."""
    fa, fb = a["files"], b["files"]
    names = sorted(set(fa) | set(fb))
    same = [n for n in names if n in fa and n in fb and fa[n]["sha256"] == fb[n]["sha256"]]
    return {
        "stage": a["stage"],
        "ids": [a["id"], b["id"]],
        "same_recipe": a["id"] == b["id"],
        "devices": [a.get("host", {}).get("device"), b.get("host", {}).get("device")],
        "files": len(names),
        "identical": len(same),
        "payload_equal": a.get("payload_digest") == b.get("payload_digest"),
        "differ": [n for n in names if n not in same][:5],
        "success": [_success(a), _success(b)],
    }


def compare_paths(a: Path, b: Path, label: str) -> list[dict]:
    ma, mb = manifests(a), manifests(b)
    common = [s for s in STAGES if s in ma and s in mb]
    if not common:
        raise SystemExit(f"collect_repro: {a} and {b} share no stage (have {sorted(ma)} and {sorted(mb)})")
    return [{"bench": "collect_repro", "pair": label, **compare(ma[s], mb[s])} for s in common]


def _line(row: Mapping) -> str:
    verdict = "identical" if row["payload_equal"] else f"{row['identical']} of {row['files']} files identical"
    recipe = "" if row["same_recipe"] else " (different ids: another recipe)"
    a, b = ({k: round(v, 3) for k, v in side.items()} for side in row["success"])
    return f"{row['pair']} {row['stage']}: {verdict}{recipe}; success {a} vs {b}"


def run(
    out_dir: Path,
    collect_args: Sequence[str],
    xla_flags: str = "",
    against: Path | None = None,
    command: Sequence[str] = COLLECT,
) -> list[dict]:
    """Two collects into fresh stores out_dir/a and out_dir/b at once, then the comparisons (rows)."""
    roots = [out_dir / "a", out_dir / "b"]
    for r in roots:
        if r.exists() and any(r.iterdir()):
            raise SystemExit(f"collect_repro: {r} is not empty; run needs fresh stores")
    out_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if xla_flags:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {xla_flags}".strip()
    procs = []
    for r in roots:
        log = open(f"{r}.log", "w")  # noqa: SIM115 (closed below)
        cmd = [*command, *collect_args, "--store", str(r)]
        procs.append((r, subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT), log))
    failed = []
    for r, proc, log in procs:
        if proc.wait() != 0:
            failed.append(f"{r}: collect failed (exit {proc.returncode}), log {r}.log")
        log.close()
    if failed:
        raise SystemExit("collect_repro: " + "; ".join(failed))
    rows = compare_paths(roots[0], roots[1], "a-b")
    if against is not None:
        # the same recipe's artifact in the other store (it may hold other seeds and presets beside it)
        for r, name in zip(roots, ("a", "b"), strict=True):
            for s, m in manifests(r).items():
                theirs = against / s / m["id"] / "manifest.json"
                if not theirs.is_file():
                    raise SystemExit(f"collect_repro: --against {against}: no {s}/{m['id']} (the same recipe)")
                rows.append({"bench": "collect_repro", "pair": f"{name}-against", **compare(m, manifests(theirs)[s])})
    for row in rows:
        row["xla_flags"] = env.get("XLA_FLAGS", "")
    return rows


def main(argv: Sequence[str] | None = None) -> list[dict]:
    argv = list(sys.argv[1:] if argv is None else argv)
    collect_args: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, collect_args = argv[:i], argv[i + 1 :]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="two fresh collects at once, compared (collect's own args after --)")
    r.add_argument("--dir", required=True, type=Path)
    r.add_argument("--xla-flags", default="")
    r.add_argument("--against", type=Path, default=None, help="a store whose collect artifacts to compare with")
    c = sub.add_parser("compare", help="two stores, packs or manifest files")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    for p in (r, c):
        p.add_argument("--out", help="append the rows to this JSONL file")
    args = ap.parse_args(argv)
    if args.command == "run":
        if not collect_args:
            raise SystemExit("collect_repro: run needs collect's arguments after --, e.g. -- --preset small --seed 1")
        rows = run(args.dir, collect_args, args.xla_flags, args.against)
    else:
        rows = compare_paths(args.a, args.b, "a-b")
    for row in rows:
        print(_line(row))
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")
    return rows


if __name__ == "__main__":
    main()
