"""A GPU lease's packs into `benchmarks/results/`: the files worth keeping, and one closed-loop row per evaluation.

    python benchmarks/lease_results.py --into benchmarks/results/gpu_issue35f_2026-12-25 --lease lease12 \
        [--rows benchmarks/results/h200_issue35_small_closed_loop.jsonl --preset small] PACK [PACK ...]

A PACK is an archive `benchmarks/gpu_run.py pack` wrote (`results_NN.tar.gz`) or the folder holding a worker's
archives; the worker's name is that folder's. From the packed store it keeps every manifest
(`<stage>_<id>.manifest.json`), each evaluation's `summary.json`, `table.md` and `episodes.jsonl` (gzipped without
a timestamp: `<stage>_<id>.episodes.jsonl.gz`, what `benchmarks/paired_gaps.py` reads), the trainings' `eval.json`
and the LAM's `codes.json`; from each worker its `steps.log`, `stage_times.json` and benchmark outputs
(`<lease>_<worker>...`). Workers sharing one store pack the same files: one copy is kept. A file already in
`--into` with other bytes is never overwritten: the command stops on the first, naming it. `--rows` appends one row
per evaluation not yet in that file (its `eval` field): card, date, commit, seed, the policy and its role, the
inference knobs, each variant's success with its 95 % interval, the headline, the funnel, the expert agreement.
"""

from __future__ import annotations

import argparse
import gzip
import io
import json
import sys
import tarfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

EVAL_FILES = ("summary.json", "table.md")
TRAIN_FILES = ("eval.json", "codes.json")  # the trainings' validation, the LAM's code statistics
VARIANTS = ("grid", "held_out", "random")
FUNNEL = ("reach", "grasp", "lift", "carry")


class LeaseError(SystemExit):
    """One line naming the file and what was expected; exit status 1."""


def archives(pack: Path) -> list[tuple[str, Path]]:
    """(worker, archive) of a pack argument: one archive, or every results_*.tar.gz of a folder."""
    if pack.is_dir():
        found = sorted(pack.glob("results_*.tar.gz"))
        if not found:
            raise LeaseError(f"lease_results: {pack}: no results_*.tar.gz in this folder (benchmarks/gpu_run.py pack)")
        return [(pack.name, p) for p in found]
    if not pack.is_file() or not pack.name.endswith(".tar.gz"):
        raise LeaseError(f"lease_results: {pack}: expected a results_*.tar.gz archive or a folder of them")
    return [(pack.parent.name, pack)]


def members(archive: Path) -> Iterable[tuple[str, bytes]]:
    try:
        with tarfile.open(archive, "r:gz") as tar:
            for info in tar:
                if info.isfile():
                    yield info.name, tar.extractfile(info).read()
    except (tarfile.TarError, OSError, EOFError) as e:
        raise LeaseError(f"lease_results: {archive}: not a readable .tar.gz ({e})") from None


def _gzip(data: bytes) -> bytes:
    buf = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, mtime=0, compresslevel=9) as f:
        f.write(data)
    return buf.getvalue()


def kept_files(lease: str, worker: str, items: Iterable[tuple[str, bytes]]) -> dict[str, bytes]:
    """{file name in --into: bytes} of one archive's members."""
    out: dict[str, bytes] = {}
    for name, data in items:
        parts = name.split("/")
        if parts[0] == "store" and len(parts) == 4:
            _, stage, id_, fname = parts
            stem = f"{stage}_{id_}"
            if fname == "manifest.json":
                out[f"{stem}.manifest.json"] = data
            elif stage.startswith("eval") and fname in EVAL_FILES:
                out[f"{stem}.{fname}"] = data
            elif stage.startswith("eval") and fname == "episodes.jsonl":
                out[f"{stem}.episodes.jsonl.gz"] = _gzip(data)
            elif fname in TRAIN_FILES:
                out[f"{stem}.{fname}"] = data
        elif name == "steps.log":
            out[f"{lease}_{worker}.steps.log"] = data
        elif name == "stage_times.json":
            out[f"{lease}_{worker}_stage_times.json"] = data
        elif parts[0] == "results" or parts[:2] == ["run", "results"]:
            rel = "/".join(parts[1:] if parts[0] == "results" else parts[2:])
            out[f"{lease}_{worker}/{rel}"] = data
    return out


def _manifests(files: Mapping[str, bytes]) -> dict[str, dict]:
    """{"stage/id": manifest} of the kept manifests."""
    out = {}
    for name, data in files.items():
        if name.endswith(".manifest.json") and "/" not in name:
            m = json.loads(data)
            out[f"{m['stage']}/{m['id']}"] = m
    return out


def _role(policy: Mapping, proprio: bool = False) -> str:
    """The report's role of a policy (`stages.pipeline.REPORT_VARIANTS`) from its summary's `policy` block and
    (the baseline's) whether it reads proprio, which its manifest's metrics say."""
    init, head = policy.get("init"), policy.get("head", "fm")
    if init == "visuomotor":
        return "baseline_fm_proprio" if proprio else "baseline_fm"
    return f"{'vipra' if init == 'pretrained' else 'scratch'}_{head}"


def closed_loop_row(ev: Mapping, summary: Mapping, policy: Mapping | None, preset: str) -> dict:
    """One evaluation as a JSONL row, in the fields the earlier `*_closed_loop.jsonl` rows have."""
    e = ev["config"]["eval"]
    row = {
        "bench": "closed_loop",
        "device": ev.get("host", {}).get("device", "").removeprefix("gpu:"),
        "date": str(ev.get("created", ""))[:10],
        "commit": str(ev.get("git_commit") or "")[:7],
        "seed": ev["seed"],
        "eval": f"{ev['stage']}/{ev['id']}",
        "policy": f"{policy['stage']}/{policy['id']}" if policy else summary["policy"].get("artifact"),
        "role": _role(summary["policy"], bool(policy and policy["metrics"].get("proprio"))),
        "preset": preset,
        "snapshot_step": e.get("snapshot_step", 0),
        "execute_steps": e.get("execute_steps"),
        "noise": e.get("noise"),
        "flow_steps": e.get("flow_steps", 0),
    }
    if policy is not None:
        ft = policy["config"]["finetune"]
        visuomotor = policy["stage"] == "finetune_visuomotor"
        optim = ft["visuomotor"]["optim"] if visuomotor else ft["optim"]
        run = ft["visuomotor"]["run"] if visuomotor else ft["run"]
        row.update(lr=optim["lr"], train_seed=policy["metrics"].get("train_seed", ev["seed"]))
        row.update(init=policy["metrics"].get("init"), train_steps=run["steps"])
        if not visuomotor:  # the token policies' augmentation (manifests older than its keys: their defaults)
            on = bool(ft.get("augment"))
            for key, default in (("augment_frames", "each"), ("augment_style", "official"), ("augment_tokens", True)):
                row[key] = ft.get(key, default) if on else None
            row["augment"] = on
        row["val_action_mse"] = policy["metrics"].get("val/action_mse")
    for v in VARIANTS:
        if v in summary["table"]:
            s = summary["table"][v]["average"]["success"]
            row.update({v: s["rate"], f"{v}_lo": s["lo"], f"{v}_hi": s["hi"]})
    row["headline"] = (summary.get("headline") or {}).get("rate")
    for k in FUNNEL:
        row[f"funnel_{k}"] = ev["metrics"].get(f"funnel/{k}")
    agree = summary.get("expert_agreement") or {}
    first = next((agree[v]["average"] for v in VARIANTS if v in agree), {})
    row.update({k: first.get(k) for k in ("expert_pos_error", "expert_gripper_agreement")})
    row["episodes"] = ev["metrics"].get("episodes")
    return row


def gather(packs: Sequence[Path], lease: str) -> dict[str, bytes]:
    """Every kept file of every pack; the same name from two workers must be the same bytes."""
    files: dict[str, bytes] = {}
    for pack in packs:
        for worker, archive in archives(pack):
            for name, data in kept_files(lease, worker, members(archive)).items():
                if name in files and files[name] != data:
                    raise LeaseError(f"lease_results: {archive}: {name} differs from another pack's copy")
                files.setdefault(name, data)
    return files


def write(into: Path, files: Mapping[str, bytes]) -> tuple[list[str], list[str]]:
    """Write the files not yet there; refuse (before writing anything) where one is there with other bytes."""
    for name, data in sorted(files.items()):
        path = into / name
        if path.exists() and path.read_bytes() != data:
            raise LeaseError(f"lease_results: {path} exists with other content; not overwritten (move it away)")
    written, same = [], []
    for name, data in sorted(files.items()):
        path = into / name
        if path.exists():
            same.append(name)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        written.append(name)
    return written, same


def rows_of(files: Mapping[str, bytes], preset: str) -> list[dict]:
    manifests = _manifests(files)
    rows = []
    for m in sorted(manifests.values(), key=lambda m: str(m.get("created"))):
        raw = files.get(f"{m['stage']}_{m['id']}.summary.json")
        if not m["stage"].startswith("eval") or raw is None:
            continue
        summary = json.loads(raw)
        policy = manifests.get(summary["policy"].get("artifact", ""))  # "finetune_scratch/<id>"
        rows.append(closed_loop_row(m, summary, policy, preset))
    return rows


def append_rows(path: Path, rows: Sequence[dict]) -> list[dict]:
    have = set()
    if path.exists():
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip():
                try:
                    have.add(json.loads(line).get("eval"))
                except json.JSONDecodeError:
                    raise LeaseError(f"lease_results: {path}:{n}: not a JSON line") from None
    new = [r for r in rows if r["eval"] not in have]
    with path.open("a") as f:
        for r in new:
            f.write(json.dumps(r) + "\n")
    return new


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("packs", nargs="+", type=Path)
    ap.add_argument("--into", required=True, type=Path, help="the results folder (created if missing)")
    ap.add_argument("--lease", required=True, help="the name the workers' files are prefixed with (lease12)")
    ap.add_argument("--rows", type=Path, help="a *_closed_loop.jsonl to append the evaluations' rows to")
    ap.add_argument("--preset", default="", help="the preset the rows name (the manifests do not)")
    args = ap.parse_args(argv)
    if args.rows and not args.preset:
        raise LeaseError("lease_results: --rows needs --preset (the manifests do not name the preset)")
    files = gather(args.packs, args.lease)
    written, same = write(args.into, files)
    print(f"{args.into}: {len(written)} files written, {len(same)} already there with the same bytes")
    if args.rows:
        new = append_rows(args.rows, rows_of(files, args.preset))
        print(f"{args.rows}: {len(new)} rows appended")
        for r in new:
            rates = ", ".join(f"{v} {100 * r[v]:.1f}" for v in VARIANTS if v in r)
            print(
                f"  {r['eval']} {r['role']} lr {r.get('lr')} noise {r['noise']} execute {r['execute_steps']}: {rates}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
