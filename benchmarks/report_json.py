"""One committed JSON of a chain's result: the report artifact's tables, the stage times and the numbers beside them.

    python benchmarks/report_json.py --store DIR --preset cpu --out benchmarks/results/cpu_preset_report.json \
        [--card "2-core CPU"] [--report ID]

Reads the newest `report` artifact of the store (or `--report ID`) and, through its inputs, the two evaluations,
their policies and everything upstream: the report's `report.json` (per policy, variant and task: success, grasp,
the other metrics and the funnel with 95 % intervals, the grid's clustered by layout), each finetune's validation
chunk MSE, the LAM's held-out code statistics, the image tokenizer's held-out PSNR and code usage, the pretrain
validation metrics, and every artifact's build time. Adds the card, the date and the commit. Prints the
ViPRA-FM − Scratch-FM gap per variant.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vipra_jax.artifacts import Artifact, ArtifactError, Store, _git_commit  # noqa: E402
from vipra_jax.store_env import add_store_arg  # noqa: E402


def _json_file(art: Artifact, name: str):
    path = art.path / name
    return json.loads(path.read_text()) if path.exists() else None


def _upstream(store: Store, art: Artifact) -> dict[str, Artifact]:
    """Every artifact the given one was built from, keyed by stage (`stage:id` where a stage occurs twice)."""
    seen: dict[str, Artifact] = {}
    todo = [art]
    while todo:
        for id_ in todo.pop().inputs.values():
            up = store.find(id_)
            key = up.stage if up.stage not in seen or seen[up.stage].id == up.id else f"{up.stage}:{up.id}"
            if key not in seen:
                seen[key] = up
                todo.append(up)
    return seen


def _commit() -> str:
    """The manifests' commit (`VIPRA_GIT_COMMIT` on a GPU copy whose .git is stale), short."""
    full = _git_commit()
    return full[:7] if full else "unknown"


def assemble(store: Store, report: Artifact, card: str, preset: str) -> dict:
    up = _upstream(store, report)
    arts = {"report": report, **up}
    policies = {}
    for role, id_ in report.inputs.items():
        pol = store.find(store.find(id_).inputs["policy"])
        policies[role] = {
            "artifact": f"{pol.stage}/{pol.id}",
            "validation": (_json_file(pol, "eval.json") or {}).get("validation"),
            "train": {k: v for k, v in pol.metrics.items() if k.startswith("train/")},
        }
    out = {
        "card": card,
        "date": dt.date.today().isoformat(),
        "commit": _commit(),
        "preset": preset,
        "report": f"report/{report.id}",
        "tables": _json_file(report, "report.json"),
        "policies": policies,
        "stage_times": sorted(
            ({"stage": a.stage, "id": a.id, "build_seconds": a.metrics.get("build_seconds")} for a in arts.values()),
            key=lambda r: r["stage"],
        ),
    }
    for stage, name, key in (("latent", "codes.json", "lam_codes"), ("tokenizer", "eval.json", "tokenizer_eval")):
        if stage in up:
            out[key] = _json_file(up[stage], name)
    if "pretrain" in up:
        out["pretrain_eval"] = _json_file(up["pretrain"], "eval.json")
    return out


def gaps(tables: dict, a: str = "ViPRA-FM", b: str = "Scratch-FM", paired: list | None = None) -> dict[str, dict]:
    """Per variant: the average success of both, the difference in points, whether the intervals are apart and,
    from the report's `gaps.json` where it has one, the paired interval of the difference over the same layouts."""
    out = {}
    if not tables or a not in tables or b not in tables:
        return out
    for variant in tables[a]["table"]:
        if variant not in tables[b]["table"]:
            continue
        ra, rb = (tables[x]["table"][variant]["average"]["success"] for x in (a, b))
        out[variant] = {
            a: ra,
            b: rb,
            "points": round(100 * (ra["rate"] - rb["rate"]), 2),
            "intervals_apart": bool(ra["lo"] > rb["hi"] or rb["lo"] > ra["hi"]),
        }
        match = [g["paired"] for g in paired or () if (g["a"], g["b"], g["variant"]) == (a, b, variant)]
        if match and match[0] is not None:
            out[variant]["paired"] = match[0]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_store_arg(ap, what="the chain's store", required=True)
    ap.add_argument("--report", default=None, help="report artifact id (default: the newest)")
    ap.add_argument("--card", default="2-core CPU")
    ap.add_argument("--preset", required=True, help="the preset the chain ran (recorded; manifests hold sections only)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    store = Store(args.store)
    if args.out.exists():
        print(f"--out {args.out}: exists; not overwritten (remove it first)", file=sys.stderr)
        return 2
    try:
        report = store.load("report", args.report) if args.report else store.latest("report")
    except ArtifactError as e:
        print(f"--store {args.store}: {e}", file=sys.stderr)
        return 2
    out = assemble(store, report, args.card, args.preset)
    out["gaps"] = gaps(out["tables"], paired=_json_file(report, "gaps.json"))
    args.out.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    for variant, g in out["gaps"].items():
        line = f"{variant}: ViPRA-FM − Scratch-FM = {g['points']:+.1f} points (intervals apart: {g['intervals_apart']}"
        if "paired" in g:
            line += f"; paired 95 %: [{100 * g['paired']['lo']:+.1f}, {100 * g['paired']['hi']:+.1f}]"
        print(line + ")")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
