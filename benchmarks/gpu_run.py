"""The GPU programme as one unattended run: steps detached from the terminal, one log each, results packed.

    python benchmarks/gpu_run.py start  RUN_DIR [--plan gpu|gpu-short|gpu-follow|PLAN.json] [--only a,b] [--redo a,b]
    python benchmarks/gpu_run.py wait   RUN_DIR --seconds N [--pack OUT]
    python benchmarks/gpu_run.py status RUN_DIR
    python benchmarks/gpu_run.py pack   RUN_DIR OUT [--store DIR] [--max-mib 16] [--max-files 8]

`start` launches a worker in a new session (no controlling terminal, stdin closed, output to RUN_DIR/worker.log),
so it survives the calling terminal and the command that started it; it returns at once. The worker runs the plan's
steps in order, each as a shell command with its own log (RUN_DIR/logs/NAME.log) and a time limit, and records
`start` / `end NAME rc=.. seconds=..` lines in RUN_DIR/steps.log. A failing step does not stop the next. A rerun
skips the steps that ended with rc=0 in an earlier run (the stages themselves also reuse what the store holds).
`wait` prints progress until the worker finishes or N seconds pass (exit 0 when finished, 3 while still running),
then packs. `pack` writes the logs, the benchmark rows (RUN_DIR/results/*.jsonl), every artifact's manifest, the
result files of the store (reports, summaries, episode rows, montages) and `stage_times.json` into at most
`max-files` tar.gz archives of at most `max-mib` MiB each, highest-value files first; what does not fit is listed in
`LEFT_OUT.txt` inside the first archive.

Plans are JSON: {"env": {NAME: VALUE}, "steps": [{"name": ..., "cmd": ..., "timeout": seconds}]}; commands see
RUN_DIR, RESULTS (RUN_DIR/results) and the plan's env (values may use $VARS of the environment). The built-in
`gpu` plan is the project's GPU programme: the `small` chain first (ViPRA-FM, Scratch-FM, the report), then the
benchmarks, quick ones first, so a lease cut short still holds the science result.
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import json
import os
import re
import signal
import subprocess
import sys
import tarfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

STEPS_LOG = "steps.log"
WORKER_LOG = "worker.log"
PID_FILE = "worker.pid"
PLAN_FILE = "plan.json"
FINISH = "finish"
TIMEOUT_RC = 124

# The small chain on one GPU; MiniLM's 88 MB of weights cannot travel with the 64 MiB tree, hence BPE text there.
# BPE text for pretraining and the baseline: MiniLM's weights cannot travel to a device without network
SMALL = "--preset small --pretrain.model.text_encoder bpe --finetune.visuomotor.text_encoder bpe --store $STORE"


def _chain(args: str, suffix: str = "") -> list[dict]:
    """`make demo`'s report for one set of stage args: ViPRA-FM, Scratch-FM and the baseline built in three processes
    at once (`--jobs 3`; one after another they do not fit a lease: the ViPRA-FM chain alone is ~20 min of it), then
    the report. Three workers sharing an H100 built the `small` three in 1290 s (RESULTS.md, 2026-12-25)."""
    return [{"name": f"demo{suffix}", "cmd": f"python -m stages.pipeline demo {args} --jobs 3", "timeout": 2400}]


GPU_PLAN = {
    "env": {"STORE": "${STORE:-/tmp/vipra_store}"},
    "steps": [
        *_chain(SMALL),
        {
            "name": "latency_small",
            "cmd": "python benchmarks/policy_latency.py --config small --batch 1 1024 "
            "--out $RESULTS/policy_latency.jsonl",
            "timeout": 240,
        },
        {
            "name": "serve_small",
            "cmd": "python benchmarks/serve_latency.py --config small --clients 1 8 64 "
            "--out $RESULTS/serve_latency.jsonl",
            "timeout": 300,
        },
        {
            "name": "mfu_small",
            "cmd": "python benchmarks/pretrain_mfu.py --config small --batch 64 --out $RESULTS/pretrain_mfu.jsonl",
            "timeout": 180,
        },
        {
            "name": "latent_analysis",
            "cmd": "python -m evals.latent_analysis --store $STORE --out $RUN_DIR/latent_analysis "
            "&& cp $RUN_DIR/latent_analysis/probe.json $RESULTS/latent_probe.json",
            "timeout": 300,
        },
        {
            "name": "eval_throughput",
            # largest first: 4096 and 1024 are the goal's rows, and each size compiles three loops (~75 s on the H200)
            "cmd": "python benchmarks/eval_throughput.py --envs 4096 1024 256 64 --config small "
            "--out $RESULTS/eval_throughput.jsonl",
            "timeout": 600,
        },
        {
            "name": "latency_7b",
            "cmd": "python benchmarks/policy_latency.py --config 7b --batch 1 --repeats 50 --no-uncached "
            "--out $RESULTS/policy_latency.jsonl",
            "timeout": 300,
        },
        {
            "name": "mfu_1b",
            "cmd": "python benchmarks/pretrain_mfu.py --config 1b --batch 16 --image-tokens 256 --text-len 64 "
            "--out $RESULTS/pretrain_mfu.jsonl",
            "timeout": 300,
        },
        {
            "name": "sim_throughput",
            "cmd": "python benchmarks/sim_throughput.py --physics-worlds 1 64 512 1024 4096 --render-worlds 1024 4096 "
            "--env-worlds 4096 --sizes 64 128 --out $RESULTS/sim_throughput.jsonl",
            "timeout": 420,
        },
    ],
}


def _steps(*names: str) -> list[dict]:
    by_name = {s["name"]: s for s in GPU_PLAN["steps"]}
    return [by_name[n] for n in names]


GPU_PLAN["steps"] += [
    {"name": "collect", "cmd": "python -m stages.collect --preset small --store $STORE", "timeout": 400},
    {"name": "latent", "cmd": "python -m stages.latent --preset small --store $STORE", "timeout": 600},
    {"name": "tokenizer", "cmd": "python -m stages.tokenizer --preset small --store $STORE", "timeout": 480},
]
# A lease too short for the chain (< ~20 minutes): the two code-usage questions first -- the small LAM on the small
# videos (speed, held-out code statistics, the action probe against a random-init LAM) and the small image
# tokenizer (held-out PSNR and code usage after the encoder-norm fix, docs/tokenizer.md) -- then the benchmarks.
GPU_SHORT_PLAN = {
    "env": GPU_PLAN["env"],
    "steps": _steps(
        "collect",
        "latent",
        "latent_analysis",
        "tokenizer",
        "eval_throughput",
        "latency_small",
        "serve_small",
        "mfu_small",
        "latency_7b",
        "mfu_1b",
    ),
}
# The follow-up to the first `small` result (2026-12-22, benchmarks/RESULTS.md): ViPRA-FM 6.1 % vs Scratch-FM 0.3 %
# on the grid, every success on the one large object. The evidence (reconstructions, montages) points at the tokens
# per frame: the demos replayed first (the loop and the action convention), then the chain again at 256 tokens a
# frame (`tokenizer.model.downsample 4`; collect, latent and labels as before), its offline chunk errors, then the
# numbers the first lease left unmeasured, quick ones first, and the batch-1 latency variants against a baseline
# measured in the same run.
DS4 = f"{SMALL} --tokenizer.model.downsample 4"
XLA_NO_CMDBUF = "XLA_FLAGS=--xla_gpu_enable_command_buffer="
LATENCY = (
    "python benchmarks/policy_latency.py --config small --batch 1 1024 --no-uncached "
    "--out $RESULTS/policy_latency.jsonl"
)
GPU_FOLLOW_PLAN = {
    "env": GPU_PLAN["env"],
    "steps": [
        _steps("collect")[0],
        {
            "name": "replay_demos",
            "cmd": "python -m evals.replay_demos --store $STORE --to-horizon --num-envs 120 "
            "--out $RESULTS/replay_demos_small.json",
            "timeout": 300,
        },
        *_chain(DS4, "_ds4"),
        {
            "name": "offline_ds4",
            "cmd": "python -m evals.policy_offline --store $STORE --out $RESULTS/policy_offline_ds4.json",
            "timeout": 300,
        },
        {
            # issue 19's learning curve: brax PPO on stack_cube's dense reach-and-grasp reward; 5M env steps took
            # 682 s on an H200 (18k env steps/s once warm; the curve flattens after ~4M, RESULTS.md)
            "name": "ppo_reach",
            "cmd": "python benchmarks/ppo_reach.py --timesteps 5000000 --evals 11 --out $RESULTS/ppo_reach.jsonl",
            "timeout": 900,
        },
        {"name": "latency_base", "cmd": LATENCY, "timeout": 200},
        {"name": "latency_unrolled", "cmd": f"{LATENCY} --unroll-euler", "timeout": 200},
        {"name": "latency_unrolled_nocmdbuf", "cmd": f"{XLA_NO_CMDBUF} {LATENCY} --unroll-euler", "timeout": 200},
        {
            # success against finetune steps (the loss was still falling at 1000): the same chain, 2000 steps
            "name": "vipra_fm_ds4_ft2000",
            "cmd": f"python -m stages.pipeline eval {DS4} --finetune.run.steps 2000",
            "timeout": 400,
        },
        _steps("latent_analysis")[0],
        {
            # 4096 worlds asked an H100 for 82 GiB buffers and ran out the step's time (2026-12-22): 1024 and 2048
            "name": "eval_throughput",
            "cmd": "python benchmarks/eval_throughput.py --envs 1024 2048 --config small "
            "--out $RESULTS/eval_throughput.jsonl",
            "timeout": 600,
        },
        _steps("sim_throughput")[0],
        {
            "name": "mfu_1b_b32",
            "cmd": "python benchmarks/pretrain_mfu.py --config 1b --batch 32 --image-tokens 256 --text-len 64 "
            "--remat dots --out $RESULTS/pretrain_mfu.jsonl",
            "timeout": 300,
        },
    ],
}
PLANS = {"gpu": GPU_PLAN, "gpu-short": GPU_SHORT_PLAN, "gpu-follow": GPU_FOLLOW_PLAN}


class PlanError(ValueError):
    """A plan file or a run directory that cannot be used; the message names it."""


@dataclass(frozen=True)
class Step:
    name: str
    cmd: str
    timeout: float


def _now() -> str:
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def load_plan(spec: str) -> dict:
    """A built-in plan by name, or a JSON plan file; checked for the fields a run needs."""
    if spec in PLANS:
        plan = PLANS[spec]
    else:
        path = Path(spec)
        try:
            plan = json.loads(path.read_text())
        except FileNotFoundError:
            raise PlanError(f"--plan {spec}: no such built-in plan ({', '.join(PLANS)}) or file") from None
        except json.JSONDecodeError as e:
            raise PlanError(f"{path}: not JSON ({e.msg} at line {e.lineno})") from None
    steps = plan.get("steps") if isinstance(plan, Mapping) else None
    if not isinstance(steps, list) or not steps:
        raise PlanError(f"plan {spec}: expected an object with a non-empty 'steps' list")
    seen = set()
    for i, s in enumerate(steps):
        if not isinstance(s, Mapping) or not isinstance(s.get("name"), str) or not isinstance(s.get("cmd"), str):
            raise PlanError(f"plan {spec}: steps[{i}] needs string 'name' and 'cmd'")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", s["name"]) or s["name"] in seen:
            raise PlanError(f"plan {spec}: steps[{i}].name {s['name']!r} must be unique, letters/digits/_.-")
        seen.add(s["name"])
        if not isinstance(s.get("timeout", 3600), int | float) or s.get("timeout", 3600) <= 0:
            raise PlanError(f"plan {spec}: steps[{i}].timeout must be a positive number of seconds")
    if not isinstance(plan.get("env", {}), Mapping):
        raise PlanError(f"plan {spec}: 'env' must be an object of strings")
    return {"env": dict(plan.get("env", {})), "steps": [dict(s) for s in steps]}


def plan_steps(plan: Mapping) -> list[Step]:
    return [Step(s["name"], s["cmd"], float(s.get("timeout", 3600))) for s in plan["steps"]]


# ---------------------------------------------------------------------------------------------- the record


def read_records(run_dir: Path) -> list[tuple[str, str, dict]]:
    """(time, event, fields) of every well-formed line of steps.log; a torn last line is ignored."""
    path = run_dir / STEPS_LOG
    if not path.exists():
        return []
    out = []
    for line in path.read_text(errors="replace").splitlines():
        parts = line.split()
        if len(parts) < 2:
            continue
        fields = {"name": parts[2]} if len(parts) > 2 else {}
        for p in parts[3:]:
            k, _, v = p.partition("=")
            if v:
                fields[k] = v
        out.append((parts[0], parts[1], fields))
    return out


def step_results(run_dir: Path) -> dict[str, dict]:
    """Per step name its last state: {"state": running|done|failed|skipped, "rc", "seconds"}."""
    res: dict[str, dict] = {}
    for _t, ev, f in read_records(run_dir):
        name = f.get("name")
        if ev == "start" and name:
            res[name] = {"state": "running"}
        elif ev == "end" and name:
            rc = int(f.get("rc", "1"))
            res[name] = {"state": "done" if rc == 0 else "failed", "rc": rc, "seconds": float(f.get("seconds", 0))}
        elif ev == "skip" and name:
            res.setdefault(name, {"state": "done", "rc": 0})
    return res


def finished(run_dir: Path) -> bool:
    recs = read_records(run_dir)
    last_begin = max((i for i, (_t, ev, _f) in enumerate(recs) if ev in ("launch", "begin")), default=-1)
    return any(ev == FINISH for _t, ev, _f in recs[last_begin + 1 :])


def _record(run_dir: Path, event: str, name: str = "", **fields) -> None:
    line = " ".join([_now(), event, *([name] if name else []), *(f"{k}={v}" for k, v in fields.items())])
    with open(run_dir / STEPS_LOG, "a") as f:
        f.write(line + "\n")
        f.flush()
        os.fsync(f.fileno())


def worker_alive(run_dir: Path) -> int | None:
    """The pid of a live worker of this run directory, else None."""
    try:
        pid = int((run_dir / PID_FILE).read_text().strip())
    except (FileNotFoundError, ValueError):
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return pid
    # a zombie (exited, not yet reaped by its parent) is not alive
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
        if state == "Z":
            return None
    except (FileNotFoundError, IndexError):
        pass
    return pid


# ---------------------------------------------------------------------------------------------- the worker


def _expand_env(env: Mapping[str, str], base: Mapping[str, str]) -> dict[str, str]:
    out = dict(base)
    for k, v in env.items():
        out[k] = subprocess.run(
            ["bash", "-c", f'printf "%s" "{v}"'], env=out, capture_output=True, text=True, check=True
        ).stdout
    return out


def run_worker(run_dir: Path, only: Sequence[str] = (), redo: Sequence[str] = ()) -> int:
    """Run the saved plan's steps (those in `only`, if given) in order; returns the number of failed steps."""
    plan = json.loads((run_dir / PLAN_FILE).read_text())
    (run_dir / "logs").mkdir(exist_ok=True)
    (run_dir / "results").mkdir(exist_ok=True)
    base = {**os.environ, "RUN_DIR": str(run_dir), "RESULTS": str(run_dir / "results"), "PYTHONUNBUFFERED": "1"}
    env = _expand_env(plan["env"], base)
    earlier = step_results(run_dir)
    _record(run_dir, "begin", pid=os.getpid())
    failed = 0
    for step in plan_steps(plan):
        if only and step.name not in only:
            continue
        if earlier.get(step.name, {}).get("state") == "done" and step.name not in redo:
            _record(run_dir, "skip", step.name, reason="done-earlier")
            continue
        _record(run_dir, "start", step.name)
        t0 = time.monotonic()
        with open(run_dir / "logs" / f"{step.name}.log", "ab") as log:
            log.write(f"# {_now()} {step.cmd}\n".encode())
            log.flush()
            proc = subprocess.Popen(
                ["bash", "-c", step.cmd],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,  # its own process group, so a timeout kills the whole step
            )
            try:
                rc = proc.wait(timeout=step.timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                rc = TIMEOUT_RC
                log.write(f"\n# {_now()} killed after its time limit of {step.timeout:.0f} s\n".encode())
        _record(run_dir, "end", step.name, rc=rc, seconds=f"{time.monotonic() - t0:.1f}")
        failed += rc != 0
    _record(run_dir, FINISH, failed=failed)
    return failed


def start(run_dir: Path, plan_spec: str, only: Sequence[str] = (), redo: Sequence[str] = ()) -> int:
    """Save the plan into `run_dir` and launch the detached worker; returns its pid."""
    plan = load_plan(plan_spec)
    names = {s["name"] for s in plan["steps"]}
    for flag, chosen in (("--only", only), ("--redo", redo)):
        unknown = sorted(set(chosen) - names)
        if unknown:
            raise PlanError(f"{flag} {unknown[0]}: the plan has no such step; its steps: {', '.join(sorted(names))}")
    run_dir.mkdir(parents=True, exist_ok=True)
    t_end = time.monotonic() + 5  # a worker that recorded its finish is exiting: give it a moment
    while worker_alive(run_dir) is not None and finished(run_dir) and time.monotonic() < t_end:
        time.sleep(0.05)
    if (pid := worker_alive(run_dir)) is not None:
        raise PlanError(f"{run_dir}: a worker (pid {pid}) is still running; wait for it or kill it first")
    (run_dir / PLAN_FILE).write_text(json.dumps(plan, indent=1))
    args = [sys.executable, str(Path(__file__).resolve()), "_work", str(run_dir)]
    args += [f"--only={','.join(only)}"] if only else []
    args += [f"--redo={','.join(redo)}"] if redo else []
    with open(run_dir / WORKER_LOG, "ab") as log:
        proc = subprocess.Popen(
            args,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # no controlling terminal: a hang-up of the caller never reaches it
            close_fds=True,
            cwd=os.getcwd(),
        )
    (run_dir / PID_FILE).write_text(str(proc.pid))
    _record(run_dir, "launch", pid=proc.pid)  # before returning: no caller takes an earlier run's finish for this one
    return proc.pid


# ---------------------------------------------------------------------------------------------- progress


def progress(run_dir: Path) -> str:
    """One block of text: each step's state and, for the running one, its elapsed time and last log line."""
    plan = json.loads((run_dir / PLAN_FILE).read_text()) if (run_dir / PLAN_FILE).exists() else {"steps": []}
    res = step_results(run_dir)
    starts = {f.get("name"): t for t, ev, f in read_records(run_dir) if ev == "start"}
    lines = []
    for s in plan["steps"]:
        r = res.get(s["name"], {"state": "pending"})
        extra = ""
        if r["state"] in ("done", "failed") and "seconds" in r:
            extra = f" rc={r['rc']} {r['seconds']:.0f}s"
        elif r["state"] == "running":
            began = dt.datetime.strptime(starts[s["name"]], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=dt.UTC)
            extra = f" {(dt.datetime.now(dt.UTC) - began).total_seconds():.0f}s | {_last_line(run_dir, s['name'])}"
        lines.append(f"  {s['name']:<18} {r['state']}{extra}")
    alive = worker_alive(run_dir)
    head = "finished" if finished(run_dir) else (f"running (pid {alive})" if alive else "not running")
    return f"[{_now()}] {run_dir}: {head}\n" + "\n".join(lines)


def _last_line(run_dir: Path, name: str) -> str:
    path = run_dir / "logs" / f"{name}.log"
    if not path.exists():
        return ""
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - 4096))
        tail = f.read().decode(errors="replace").replace("\r", "\n").strip().splitlines()
    return (tail[-1] if tail else "")[:160]


def wait(run_dir: Path, seconds: float, poll: float = 15.0, report_every: float = 60.0) -> bool:
    """Print progress until the worker finishes or `seconds` pass; True when finished."""
    t_end = time.monotonic() + seconds
    last_report = -1e9
    last_state = None
    while True:
        done = finished(run_dir) or worker_alive(run_dir) is None
        state = json.dumps(step_results(run_dir), sort_keys=True)
        now = time.monotonic()
        if done or state != last_state or now - last_report >= report_every:
            print(progress(run_dir), flush=True)
            last_report, last_state = now, state
        if done:
            return finished(run_dir)
        if now >= t_end:
            return False
        time.sleep(min(poll, max(0.0, t_end - now)))


# ---------------------------------------------------------------------------------------------- packing

# Payload files of the store worth bringing back, most valuable first (a rank per name; others are not packed).
STORE_FILES = (
    "report.json",
    "report.md",
    "summary.json",
    "table.md",
    "ablations.json",
    "ablations.md",
    "eval.json",
    "codes.json",
    "metrics.jsonl",
    "episodes.jsonl",
    "smoothness.png",
    "reconstructions.png",
    "predictions.png",
    "montage.mp4",
)
LOG_TAIL_BYTES = 1 << 20  # logs are packed from their last MiB (progress bars make them long)


def stage_times(store: Path) -> list[dict]:
    """Every artifact of the store: stage, id, build seconds, creation time and its scalar metrics."""
    rows = []
    for manifest in sorted(store.glob("*/*/manifest.json")):
        try:
            m = json.loads(manifest.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        metrics = m.get("metrics", {})
        rows.append(
            {
                "stage": m.get("stage", manifest.parent.parent.name),
                "id": m.get("id", manifest.parent.name),
                "build_seconds": metrics.get("build_seconds"),
                "created": m.get("created"),
                "inputs": m.get("inputs"),
                "metrics": {k: v for k, v in metrics.items() if isinstance(v, int | float | str | bool)},
            }
        )
    return sorted(rows, key=lambda r: str(r["created"]))


def collect_files(run_dir: Path, store: Path | None) -> list[tuple[str, bytes]]:
    """(archive name, content) of everything worth packing, most valuable first."""
    out: list[tuple[str, bytes]] = []
    for name in (STEPS_LOG, PLAN_FILE, WORKER_LOG):
        if (run_dir / name).exists():
            out.append((name, (run_dir / name).read_bytes()))
    for p in sorted((run_dir / "results").glob("*")) if (run_dir / "results").exists() else []:
        if p.is_file():
            out.append((f"results/{p.name}", p.read_bytes()))
    if store is not None and store.exists():
        out.append(("stage_times.json", json.dumps(stage_times(store), indent=1).encode()))
        for m in sorted(store.glob("*/*/manifest.json")):
            out.append((f"store/{m.parent.parent.name}/{m.parent.name}/manifest.json", m.read_bytes()))
    for p in sorted((run_dir / "logs").glob("*.log")) if (run_dir / "logs").exists() else []:
        data = p.read_bytes()
        out.append((f"logs/{p.name}", data[-LOG_TAIL_BYTES:]))
    extra = [p for p in sorted(run_dir.rglob("*")) if p.is_file() and p.parent.name not in ("logs", "results")]
    for p in extra:
        rel = p.relative_to(run_dir).as_posix()
        if rel not in (STEPS_LOG, PLAN_FILE, WORKER_LOG, PID_FILE):
            out.append((f"run/{rel}", p.read_bytes()))
    if store is not None and store.exists():
        rank = {n: i for i, n in enumerate(STORE_FILES)}
        found = [p for p in store.glob("*/*/*") if p.is_file() and p.name in rank]
        for p in sorted(found, key=lambda p: (rank[p.name], str(p))):
            out.append((f"store/{p.parent.parent.name}/{p.parent.name}/{p.name}", p.read_bytes()))
    return out


def _tar(members: Iterable[tuple[str, bytes]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=6) as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            info.mtime = 0
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def pack(run_dir: Path, out: Path, store: Path | None, max_bytes: int, max_files: int) -> list[Path]:
    """Write the run's results into at most `max_files` archives of at most `max_bytes` each; returns them."""
    files = collect_files(run_dir, store)
    budget = max_bytes - min(64 << 10, max_bytes // 16)  # room for tar headers and the gzip trailer
    archives: list[list[tuple[str, bytes]]] = []
    sizes: list[int] = []
    left_out = []
    for name, data in files:
        need = len(data) + 1024
        if need > budget:
            left_out.append(f"{name} ({len(data)} bytes: larger than one archive)")
            continue
        # first archive with room; a new one while the count allows
        for i, used in enumerate(sizes):
            if used + need <= budget:
                archives[i].append((name, data))
                sizes[i] += need
                break
        else:
            if len(archives) < max_files:
                archives.append([(name, data)])
                sizes.append(need)
            else:
                left_out.append(f"{name} ({len(data)} bytes: no archive left)")
    if not archives:
        archives.append([])
    archives[0].insert(0, ("LEFT_OUT.txt", ("\n".join(left_out) + "\n").encode()))
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, members in enumerate(archives):
        path = out / f"results_{i:02d}.tar.gz"
        data = _tar(members)
        if len(data) > max_bytes:  # only incompressible data near the limit can get here
            raise PlanError(f"{path}: {len(data)} bytes exceed --max-mib; lower the budget")
        path.write_bytes(data)
        paths.append(path)
    return paths


# ---------------------------------------------------------------------------------------------- command line


def _names(value: str) -> list[str]:
    return [v for v in value.split(",") if v]


# Not the shared `--store` (vipra_jax/store_env.py): its default is the run's own store, never $VIPRA_ARTIFACTS.
PACK_STORE_HELP = "the artifact store to pack (default: the plan's $STORE, where its steps wrote)"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks/gpu_run.py", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("start")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--plan", default="gpu")
    p.add_argument("--only", type=_names, default=[])
    p.add_argument("--redo", type=_names, default=[])
    p = sub.add_parser("wait")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--poll", type=float, default=15.0)
    p.add_argument("--pack", type=Path, default=None, help="pack the results into this folder afterwards")
    p.add_argument("--store", type=Path, default=None, metavar="DIR", help=PACK_STORE_HELP)
    p.add_argument("--max-mib", type=float, default=16.0)
    p.add_argument("--max-files", type=int, default=8)
    p = sub.add_parser("status")
    p.add_argument("run_dir", type=Path)
    p = sub.add_parser("pack")
    p.add_argument("run_dir", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--store", type=Path, default=None, metavar="DIR", help=PACK_STORE_HELP)
    p.add_argument("--max-mib", type=float, default=16.0)
    p.add_argument("--max-files", type=int, default=8)
    p = sub.add_parser("_work")  # the detached worker (started by `start`)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--only", type=_names, default=[])
    p.add_argument("--redo", type=_names, default=[])
    args = ap.parse_args(argv)
    try:
        run_dir = args.run_dir.resolve()
        if args.command == "_work":
            return min(run_worker(run_dir, args.only, args.redo), 1)
        if args.command == "start":
            pid = start(run_dir, args.plan, args.only, args.redo)
            print(f"started worker pid {pid}; progress: python benchmarks/gpu_run.py status {run_dir}")
            return 0
        if not (run_dir / PLAN_FILE).exists():
            raise PlanError(f"{run_dir}: not a run directory (no {PLAN_FILE}); start one first")
        if args.command == "status":
            print(progress(run_dir))
            return 0 if finished(run_dir) else 3
        store = args.store or _store_of(run_dir)
        if args.command == "wait":
            done = wait(run_dir, args.seconds, poll=args.poll)
            if args.pack is not None:
                for path in pack(run_dir, args.pack, store, int(args.max_mib * (1 << 20)), args.max_files):
                    print(f"packed {path} ({path.stat().st_size / (1 << 20):.1f} MiB)")
            return 0 if done else 3
        for path in pack(run_dir, args.out, store, int(args.max_mib * (1 << 20)), args.max_files):
            print(f"packed {path} ({path.stat().st_size / (1 << 20):.1f} MiB)")
        return 0
    except PlanError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def _store_of(run_dir: Path) -> Path | None:
    """The store the plan's steps wrote to (its STORE env, expanded as the worker did), if it exists."""
    plan = json.loads((run_dir / PLAN_FILE).read_text())
    if "STORE" not in plan.get("env", {}):
        return None
    env = _expand_env({"STORE": plan["env"]["STORE"]}, os.environ)
    path = Path(env["STORE"])
    return path if path.exists() else None


if __name__ == "__main__":
    raise SystemExit(main())
