"""The pipeline through the artifact store: every command builds what it needs, reusing what exists.

    python -m stages.pipeline eval       [--preset P] [--seed S] [--store DIR] [--SECTION.KEY VALUE ...]
    python -m stages.pipeline report     ViPRA-FM/AR, Scratch-FM/AR and the baseline (without, with proprio)
                                         evaluations -> the `report` artifact (`--roles`: some of them)
    python -m stages.pipeline ablations  ViPRA, -AC, -SP2, -LA, +SP3, Scratch -> the `ablations` artifact
    python -m stages.pipeline demo       collect -> ... -> eval for ViPRA-FM, Scratch-FM and the visuomotor
                                         baseline, and their report
    python -m stages.pipeline budget     every `finetune.run.snapshot_steps` snapshot (and the final weights) of
                                         each `--roles` policy evaluated -> budget.md/json/png in `--out`
    python -m stages.pipeline repro      the tiny pipeline built twice into fresh stores; every payload compared

Inputs are passed explicitly from stage to stage (never "the latest"), so a config variant (e.g. the -SP2
ablation) gets its own pretrain, policy and evaluation and shares everything upstream that its config does not
touch (`make ablations` retrains only what each variant changes).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from evals import report as R
from evals.report_html import write_report_html
from stages import collect, evaluate, finetune, latent, pretrain, tokenizer, visuomotor  # noqa: F401 (the registry's)
from stages.runner import Stage, build, seed_arg
from vipra_jax import config as config_lib
from vipra_jax.artifacts import MANIFEST, Artifact, ArtifactError, Store
from vipra_jax.config import Config, ConfigError
from vipra_jax.data.episode import EpisodeError
from vipra_jax.registry import stages as stage_registry
from vipra_jax.registry.stages import STAGES as STAGE_REGISTRY
from vipra_jax.registry.stages import StageEntry
from vipra_jax.store_env import add_store_arg, command_prog, run_command, store_from_arg

Log = Callable[[str], None]


def _stderr(s: str) -> None:
    print(s, file=sys.stderr)


def registered_stages(entries: tuple[StageEntry, ...] = STAGE_REGISTRY) -> tuple[Stage, ...]:
    """The `Stage` of each registry entry (vipra_jax/registry/stages.py), in pipeline order."""
    return tuple(getattr(importlib.import_module(e.module), e.attr) for e in entries)


def build_chain(
    cfg: Config, seed: int, store: Store, log: Log = _stderr, entries: tuple[StageEntry, ...] = STAGE_REGISTRY
) -> dict[str, Artifact]:
    """The registry's chain for `cfg.finetune.init`, in pipeline order, each input explicit: pretrained, collect ->
    latent -> tokenizer -> pretrain -> finetune -> eval; scratch, collect -> tokenizer -> finetune -> eval (no LAM,
    no video tokens: it reads neither); visuomotor, demos ->
    finetune_visuomotor -> eval_visuomotor. A stage's input of role r is the artifact just built of the stage its
    `Stage.inputs[r]` names (optional roles are left out). Keys: each entry's role (`policy`, `eval`) or name."""
    chain = stage_registry.chain(cfg.finetune.init, entries)
    built: dict[str, Artifact] = {}
    out: dict[str, Artifact] = {}
    for entry, stage in zip(chain, registered_stages(chain), strict=True):
        missing = [f"{r} <- {p}" for r, p in stage.inputs.items() if r not in stage.optional and p not in built]
        if missing:
            raise ConfigError(
                f"stage registry: {stage.name} needs {missing}, which no earlier stage of its chain builds"
            )
        inputs = {r: built[p] for r, p in stage.inputs.items() if r not in stage.optional}
        built[stage.name] = out[entry.role or entry.name] = build(stage, cfg, seed, store, inputs, log=log)
    return out


def variant(cfg: Config, keys: Mapping[str, object]) -> Config:
    """`cfg` with some dotted keys set: variant(cfg, {"finetune.model.head": "ar"})."""
    return config_lib.override(cfg, keys)


REPORT_VARIANTS = {
    "vipra_fm": {"finetune.model.head": "fm", "finetune.init": "pretrained"},
    "vipra_ar": {"finetune.model.head": "ar", "finetune.init": "pretrained"},
    "scratch_fm": {"finetune.model.head": "fm", "finetune.init": "scratch"},
    "scratch_ar": {"finetune.model.head": "ar", "finetune.init": "scratch"},
    # the calibrating pixel policy (docs/baseline.md), without and with the proprio vector ViPRA never reads
    "baseline_fm": {"finetune.init": "visuomotor"},
    "baseline_fm_proprio": {"finetune.init": "visuomotor", "finetune.visuomotor.proprio": True},
}
# `make demo`'s table: ViPRA-FM and Scratch-FM beside the baseline
DEMO_ROLES = ("vipra_fm", "scratch_fm", "baseline_fm")
# As the paper's ablation table: -AC drops chunking in both stages (1 latent transition, 1-step actions, so the
# policy replans every step); +SP3 moves future-frame prediction from pretraining into finetuning (pretrain "H-step
# L", finetune "FS + H-step A"), where the actions attend to the generated frame.
ABLATION_VARIANTS = {
    "vipra": {},
    "no_ac": {"pretrain.model.latent_chunk": 1, "finetune.model.action_chunk": 1, "eval.execute_steps": 1},
    "no_sp2": {"pretrain.model.future_frame": False},
    "no_la": {"pretrain.model.latent_actions": False},
    "plus_sp3": {"pretrain.model.future_frame": False, "finetune.model.future_frame_loss": True},
    "scratch": {"finetune.init": "scratch"},
}


def _report(stage, variants: Mapping[str, dict], cfg: Config, seed: int, store: Store, log: Log) -> Artifact:
    evals = {}
    for role, keys in variants.items():
        log(f"[pipeline] {stage.name}: {role}")
        evals[role] = build_chain(variant(cfg, keys), seed, store, log)["eval"]
    return build(stage, cfg, seed, store, evals, log=log)


def report(cfg: Config, seed: int, store: Store, roles: Sequence[str] = tuple(REPORT_VARIANTS), log: Log = _stderr):
    _check_roles("report", roles)
    return _report(evaluate.REPORT, {r: REPORT_VARIANTS[r] for r in roles}, cfg, seed, store, log)


def _check_roles(command: str, roles: Sequence[str]) -> None:
    unknown = [r for r in roles if r not in REPORT_VARIANTS]
    if unknown or not roles:
        raise ConfigError(f"{command} --roles: {unknown or 'none'}; expected some of {', '.join(REPORT_VARIANTS)}")


def variant_args(keys: Mapping[str, object]) -> list[str]:
    """A variant's dotted keys as command-line overrides (`--finetune.init scratch`, booleans `true`/`false`)."""
    return [a for k, v in keys.items() for a in (f"--{k}", str(v).lower() if isinstance(v, bool) else str(v))]


def run_parallel(
    commands: Mapping[str, Sequence[str]], jobs: int, env: Mapping[str, str], log: Log = _stderr
) -> list[str]:
    """Run each named command (argv) as its own process, `jobs` at a time in the given order, every output line
    passed on prefixed `[name]`; returns one line per command that failed, naming it, its exit status and its last
    output lines."""
    if jobs < 1:
        raise ConfigError(f"--jobs: {jobs}; expected 1 or more")

    def one(item: tuple[str, Sequence[str]]) -> str | None:
        name, argv = item
        tail: list[str] = []
        with subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(env)) as p:
            for line in p.stdout:
                log(f"[{name}] {line.rstrip()}")
                tail = [*tail, line.rstrip()][-5:]
        return None if p.returncode == 0 else f"{name}: exit {p.returncode}; last lines: " + " | ".join(tail)

    with ThreadPoolExecutor(max_workers=jobs) as pool:  # a thread a running process, started in the given order
        return [f for f in pool.map(one, commands.items()) if f is not None]


# Flags of this command line that take a value and are not passed on to a child `eval` (--lock-timeout is)
PIPELINE_FLAGS = ("--seed", "--store", "--repro-dir", "--roles", "--out", "--jobs")


def build_evals_in_parallel(
    argv: Sequence[str], roles: Sequence[str], seed: int, store: Store, jobs: int, log: Log = _stderr
) -> None:
    """Each role's chain (`eval` with its variant's keys) built by its own `python -m stages.pipeline eval` process,
    `jobs` at a time, into one store (its locks build each shared upstream artifact once); the report that follows
    then finds every evaluation built. On a GPU each process gets a `jobs`-th of the memory
    (`XLA_PYTHON_CLIENT_MEM_FRACTION`, unless set)."""
    _check_roles("report", roles)
    overrides = _strip([a for a in argv if a not in ("report", "demo")], PIPELINE_FLAGS)
    commands = {
        role: [
            sys.executable,
            "-m",
            "stages.pipeline",
            "eval",
            *overrides,
            *variant_args(REPORT_VARIANTS[role]),
            "--seed",
            str(seed),
            "--store",
            str(store.root),
        ]
        for role in roles
    }
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / min(jobs, len(roles)):.2f}")
    t0 = time.perf_counter()
    failed = run_parallel(commands, jobs, env, log)
    log(f"[pipeline] {len(roles)} chains, {jobs} at a time: {time.perf_counter() - t0:.0f}s")
    if failed:
        raise ArtifactError("a chain failed: " + "; ".join(failed))


def ablations(cfg: Config, seed: int, store: Store, log: Log = _stderr) -> Artifact:
    return _report(evaluate.ABLATIONS, ABLATION_VARIANTS, cfg, seed, store, log)


def budget(
    cfg: Config, seed: int, store: Store, roles: Sequence[str], out: Path, log: Log = _stderr
) -> dict[str, dict[int, Artifact]]:
    """Success against finetune steps: for each role, one training run (its snapshots at
    `finetune.run.snapshot_steps`, the baseline's at `finetune.visuomotor.run.snapshot_steps`) and an evaluation of
    each snapshot and of the final weights (`eval.snapshot_step`, a distinct eval artifact each); `out` gets
    budget.md (the table), budget.json and budget.png (the curves)."""
    _check_roles("budget", roles)
    evals: dict[str, dict[int, Artifact]] = {}
    for role in roles:
        base = variant(cfg, REPORT_VARIANTS[role])
        # the baseline trains with its own run part (finetune.visuomotor.run: steps and snapshots)
        run = base.finetune.visuomotor.run if base.finetune.init == "visuomotor" else base.finetune.run
        evals[role] = {}
        for step in (*run.snapshot_steps, 0):  # upstream is shared: only the eval's config differs
            log(f"[pipeline] budget: {role} at {step or run.steps} finetune steps")
            evals[role][step or run.steps] = build_chain(variant(base, {"eval.snapshot_step": step}), seed, store, log)[
                "eval"
            ]
    curves = {
        evaluate.REPORT_COLUMNS.get(role, role): {
            steps: json.loads(art.file("summary.json").read_text()) for steps, art in by_step.items()
        }
        for role, by_step in evals.items()
    }
    out.mkdir(parents=True, exist_ok=True)
    sources = {
        evaluate.REPORT_COLUMNS.get(r, r): {s: f"{a.stage}/{a.id}" for s, a in b.items()} for r, b in evals.items()
    }
    md = f"# Success against finetune steps (preset {cfg.preset}, seed {seed}; 95 % intervals)\n\n"
    md += R.budget_table(curves, cfg.eval.variants) + "\nSources: " + json.dumps(sources) + "\n"
    (out / "budget.md").write_text(md)
    rows = {v: R.budget_rows(curves, v) for v in cfg.eval.variants}
    (out / "budget.json").write_text(json.dumps({"rows": rows, "sources": sources}, indent=1, sort_keys=True))
    R.budget_figure(out / "budget.png", curves, cfg.eval.variants)
    return evals


# ---------------------------------------------------------------------------------------------- reproducibility
# Manifest fields that may differ between two builds of the same recipe: when, where, and how long.
VOLATILE = ("created", "host")


def _comparable(manifest: Mapping) -> dict:
    m = {k: v for k, v in manifest.items() if k not in VOLATILE}
    m["metrics"] = {k: v for k, v in manifest["metrics"].items() if k != "build_seconds" and not k.startswith("time/")}
    return m


def compare_stores(a: Store, b: Store) -> list[str]:
    """Differences between two stores: artifacts present in one only, manifest fields, payload files (by hash)."""
    ka = {(x.stage, x.id): x for x in a.list()}
    kb = {(x.stage, x.id): x for x in b.list()}
    diffs = [f"{s}/{i}: only in {a.root}" for s, i in sorted(ka.keys() - kb.keys())]
    diffs += [f"{s}/{i}: only in {b.root}" for s, i in sorted(kb.keys() - ka.keys())]
    for key in sorted(ka.keys() & kb.keys()):
        ma, mb = ka[key].manifest, kb[key].manifest
        name = f"{key[0]}/{key[1]}"
        for f in sorted(set(ma["files"]) | set(mb["files"])):
            ha, hb = (m["files"].get(f, {}).get("sha256") for m in (ma, mb))
            if ha != hb:
                diffs.append(f"{name}: file {f} differs (sha256 {str(ha)[:12]} vs {str(hb)[:12]})")
        ca, cb = _comparable(ma), _comparable(mb)
        for field in sorted(set(ca) | set(cb)):
            if field != "files" and ca.get(field) != cb.get(field):
                diffs.append(f"{name}: {MANIFEST} field {field!r} differs: {ca.get(field)!r} vs {cb.get(field)!r}")
    return diffs


def repro(argv: Sequence[str], roots: Sequence[Path], seed: int, log: Log = _stderr) -> list[str]:
    """Build the pipeline (`eval` with these config args) into each fresh store, concurrently in separate
    processes (nothing shared but the code), then compare the stores; returns the differences."""
    for root in roots:
        if root.exists() and any(root.iterdir()):
            raise ArtifactError(f"repro: {root} is not empty; it needs fresh stores")
    t0 = time.perf_counter()
    procs = []
    for root in roots:
        cmd = [sys.executable, "-m", "stages.pipeline", "eval", "--seed", str(seed), "--store", str(root), *argv]
        logf = open(f"{root}.log", "w")  # noqa: SIM115 (closed below)
        procs.append((root, subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT), logf))
    failed = []
    for root, proc, logf in procs:
        if proc.wait() != 0:
            failed.append(f"{root}: the pipeline failed (exit {proc.returncode}); its log is {root}.log")
        logf.close()
    log(f"[repro] built the pipeline into {len(roots)} stores in {time.perf_counter() - t0:.0f}s")
    if failed:
        for root, _, _ in procs:
            log(Path(f"{root}.log").read_text()[-3000:])
        return failed
    return compare_stores(*(Store(r) for r in roots))


# ---------------------------------------------------------------------------------------------- command line
def _print_file(art: Artifact, rel: str) -> None:
    print(art.file(rel).read_text())
    print(f"({art.stage}/{art.id}: {art.path})")


def _print_pages(store: Store, art: Artifact) -> None:
    """Where to look: each evaluation's montage, then (the last line) the report's page for a browser."""
    for role, eval_id in art.inputs.items():
        ev = store.find(eval_id, verify=False)
        if "montage.mp4" in ev.files:
            print(f"montage {role}: {ev.file('montage.mp4')}")
    print(f"open in a browser: {write_report_html(store, art).resolve()}")


def _strip(argv: Sequence[str], flags: Sequence[str]) -> list[str]:
    """argv without the given `--flag VALUE` / `--flag=VALUE` options."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in flags:
            skip = True
        elif not any(a.startswith(f + "=") for f in flags):
            out.append(a)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog=command_prog("python -m stages.pipeline"),
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("command", choices=("eval", "report", "ablations", "demo", "repro", "budget"))
    parser.add_argument("--seed", type=seed_arg, default=0)
    add_store_arg(parser)
    parser.add_argument("--repro-dir", default=None, help="repro: parent of the two fresh stores (default: a temp dir)")
    parser.add_argument(
        "--roles", default=None, help="budget (default vipra_fm,scratch_fm), report (default all): the report roles"
    )
    parser.add_argument("--out", default="budget", help="budget: the directory for budget.md/json/png")
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="report, demo: build the policies' chains in this many processes at once (one GPU: 3 for demo)",
    )

    def body() -> int:
        cfg, rest = config_lib.parse_args(argv)
        args = parser.parse_args(rest)
        store = store_from_arg(args.store)
        roles = None if args.roles is None else [r.strip() for r in args.roles.split(",") if r.strip()]
        if args.command == "eval":
            _print_file(build_chain(cfg, args.seed, store)["eval"], "table.md")
        elif args.command == "report":
            roles = tuple(REPORT_VARIANTS) if roles is None else roles
            if args.jobs > 1:
                build_evals_in_parallel(argv, roles, args.seed, store, args.jobs)
            art = report(cfg, args.seed, store, roles=roles)
            _print_file(art, "report.md")
            _print_pages(store, art)
        elif args.command == "demo":
            t0 = time.perf_counter()
            if args.jobs > 1:
                build_evals_in_parallel(argv, DEMO_ROLES, args.seed, store, args.jobs)
            art = report(cfg, args.seed, store, roles=DEMO_ROLES)
            _print_file(art, "report.md")
            print(f"demo: {time.perf_counter() - t0:.0f}s")
            _print_pages(store, art)
        elif args.command == "ablations":
            art = ablations(cfg, args.seed, store)
            _print_file(art, "ablations.md")
            _print_pages(store, art)
        elif args.command == "budget":
            budget(cfg, args.seed, store, ["vipra_fm", "scratch_fm"] if roles is None else roles, Path(args.out))
            print((Path(args.out) / "budget.md").read_text())
        else:
            overrides = [a for a in argv if a not in ("repro",)]
            overrides = _strip(overrides, PIPELINE_FLAGS)
            with tempfile.TemporaryDirectory(dir=args.repro_dir) as tmp:
                roots = [Path(tmp) / "a", Path(tmp) / "b"]
                diffs = repro(overrides, roots, args.seed)
                n = len(Store(roots[0]).list()) if roots[0].exists() else 0
            if diffs:
                print(f"repro: FAILED, {len(diffs)} difference(s) between two builds:", file=sys.stderr)
                for d in diffs:
                    print(f"  {d}", file=sys.stderr)
                return 1
            print(f"repro: ok, {n} artifacts identical across two fresh builds (preset {cfg.preset}): every payload")
            print("file by sha256, every manifest field but created, host and timings")
        return 0

    return run_command(body, EpisodeError)


if __name__ == "__main__":
    raise SystemExit(main())
