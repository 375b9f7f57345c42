"""`vipra`: one command for the whole project: every stage, evaluation, analysis and benchmark, the store, episodes.

vipra <stage module> [ARGS]             a stage (`vipra latent --help` lists its config keys): the modules of the
                                        stage registry (vipra_jax/registry/stages.py) and `pipeline`; the same as
                                        `python -m stages.<module> ARGS`
vipra <evaluation> [ARGS]               an evaluation or analysis: `python -m evals.<name> ARGS`
vipra bench <benchmark> [ARGS]          a benchmark script of a checkout: `python benchmarks/<name>.py ARGS`

vipra artifacts ls [--stage S]          one line per artifact, oldest first, with its code version
vipra artifacts show ID                 the manifest (ID may be a prefix or stage/prefix)
vipra artifacts verify [ID ...]         re-hash every payload file (all artifacts if none given)
vipra artifacts gc [--keep N] [--legacy] [--work] [--dry-run]   only in a marked store (docs/artifacts.md)
vipra artifacts adopt                   mark an existing store made by an older version (and seal its manifests)
vipra artifacts bundle ID ... --out F   the artifacts and every input they use, verified, as one tar (another store's)
vipra artifacts unbundle F              add a bundle's artifacts to the store: each verified, nothing replaced
vipra episodes validate PATH ... [--action-dim 7]   check MCAP episode files (or directories) against the format
vipra ingest lerobot PATH [--kind K]     a LeRobot v2.1/v3.0 dataset -> a `videos` or `demos` artifact
vipra ingest videos DIR --labels FILE   video clips + SSv2-style labels -> an actionless `videos` artifact
vipra ingest mcap DIR [--kind K]         a folder of MCAP episode files -> a `videos` or `demos` artifact
vipra export lerobot ID OUT [--version v3.0|v2.1]   a videos/demos artifact as a LeRobot dataset
vipra serve --policy ID [--port 8000]     a finetune artifact behind openpi's websocket protocol (docs/serving.md)
vipra eval-remote --server ws://H:P      the closed-loop Bridge evaluation through such a server
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from vipra_jax import code_version as code_lib
from vipra_jax.artifacts import (
    MANIFEST_DIGEST,
    STORE_MARKER,
    Artifact,
    ArtifactCorrupted,
    GcFailed,
    Store,
)
from vipra_jax.code_version import CodeVersion
from vipra_jax.registry.commands import BENCHMARKS, EVALS
from vipra_jax.registry.stages import STAGES
from vipra_jax.store_env import add_store_arg, run_command, store_from_arg

LEGACY_NOTE = (
    "built before code versions entered artifact ids: the code that built them is unknown, so no build uses them; "
    "`vipra artifacts gc --legacy` removes them"
)


def _store(args: argparse.Namespace) -> Store:
    """The store a command names; it must exist (a mistyped --store is an error, not an empty store)."""
    store = store_from_arg(args.store)
    store.require_root()
    return store


class _Today:
    """Today's code version of each module named in manifests, computed once per module."""

    def __init__(self) -> None:
        self._seen: dict[str, CodeVersion | None] = {}

    def mark(self, art: Artifact) -> str:
        """'' if today's code built it, '*' if other code did, '?' if its module's source is not found."""
        module = art.code.module
        if module not in self._seen:
            self._seen[module] = code_lib.current(module)
        today = self._seen[module]
        return "?" if today is None else "" if today.version == art.code.version else "*"


def _cmd_ls(args: argparse.Namespace) -> int:
    store = _store(args)
    arts, legacy, unfinished = store.list(args.stage), store.legacy(args.stage), store.unfinished()
    if not arts and not legacy:
        print(f"no artifacts in {store.root}")
    if arts:
        today = _Today()
        print(
            f"{'stage':<17} {'id':<16} {'code':<9} {'created (UTC)':<19} {'seed':>5}  {'files':>5}  {'MiB':>8}  inputs"
        )
        marks = []
        for a in arts:
            size = sum(f["bytes"] for f in a.manifest["files"].values()) / 2**20
            ins = ", ".join(f"{r}={i}" for r, i in a.inputs.items()) or "-"
            created = a.manifest["created"][:19]
            marks.append(today.mark(a))
            code = a.code.version[:8] + marks[-1]
            print(
                f"{a.stage:<17} {a.id:<16} {code:<9} {created:<19} {a.seed:>5}  {len(a.files):>5}  {size:>8.2f}  {ins}"
            )
        if "*" in marks:
            print("* built by other code than this checkout's: a build never reuses it (it is taken only if named)")
        if "?" in marks:
            print("? the module that built it is not in this checkout")
    for path in legacy:
        print(f"{'LEGACY ' + path.parent.name:<17} {path.name:<16}")
    if legacy:
        print(f"{len(legacy)} legacy artifact(s), {LEGACY_NOTE}")
    if unfinished and not args.stage:
        print(
            f"{len(unfinished)} unfinished build(s) in {store.root / '.work'}: they resume only when the same recipe "
            "and code are built again; `vipra artifacts gc --work` removes them"
        )
    unreadable = store.unreadable() if not args.stage else []
    if unreadable:
        print(
            f"{len(unreadable)} director{'y' if len(unreadable) == 1 else 'ies'} named like artifacts cannot be read "
            f"(first: {unreadable[0][0].relative_to(store.root)}); `vipra artifacts verify` says why"
        )
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    art = _store(args).find(args.id, verify=False)
    print(json.dumps(art.manifest, indent=2, sort_keys=True))
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    store = _store(args)
    targets = [store.find(i, verify=False) for i in args.ids] if args.ids else store.list()
    legacy = [] if args.ids else store.legacy()
    bad, unsealed, today = 0, 0, _Today()
    for a in targets:
        try:
            store.verify(a.stage, a.id, deep=True)
            other = {"*": ", built by other code than this checkout's", "?": ", its module is not in this checkout"}
            note = other.get(today.mark(a), "")
            if not store.sealed(a):
                unsealed += 1
                note += f", no {MANIFEST_DIGEST}: its manifest predates manifest digests"
            print(f"ok       {a.stage}/{a.id} ({len(a.files)} files, code {a.code.version}{note})")
        except ArtifactCorrupted as e:
            bad += 1
            print(f"CORRUPT  {a.stage}/{a.id}: {e}")
    unreadable = [] if args.ids else store.unreadable()
    for path, why in unreadable:
        bad += 1
        print(f"CORRUPT  {path.relative_to(store.root)}: {why}")
    for path in legacy:
        print(f"LEGACY   {path.parent.name}/{path.name}")
    ok = len(targets) - (bad - len(unreadable))
    print(f"{ok} ok, {bad} corrupt" + (f", {len(legacy)} legacy ({LEGACY_NOTE})" if legacy else ""))
    if unsealed:
        print(f"{unsealed} manifest(s) without a digest: `vipra artifacts adopt` writes them")
    return 1 if bad or legacy else 0


def _keep_arg(text: str) -> int:
    """`gc --keep N`: N >= 1 (0 or less would remove every artifact of every stage)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a count of artifacts per stage (>= 1), got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(
            f"expected a count of artifacts per stage (>= 1), got {n}: that would remove every artifact"
        )
    return n


def _cmd_gc(args: argparse.Namespace) -> int:
    store = _store(args)
    failed: list[str] = []
    try:
        result = store.gc(keep=args.keep, legacy=args.legacy, work=args.work, dry_run=args.dry_run)
    except GcFailed as e:
        result, failed = e.result, e.result.failed
    verb = "would remove" if args.dry_run else "removed"
    moved = "would move" if args.dry_run else "moved"
    for p in result.removed:
        print(f"{verb} {p}")
    for src, dest in result.quarantined:
        print(f"{moved} {src} -> {dest} (files but no manifest: quarantined, not deleted)")
    print(
        f"{verb} {len(result.removed)} paths"
        + (f", {moved} {len(result.quarantined)} to quarantine" if result.quarantined else "")
    )
    for line in failed:
        print(f"error: {line}", file=sys.stderr)
    if failed:
        print(f"error: gc: {len(failed)} removal(s) failed; the store is as listed above", file=sys.stderr)
    return 1 if failed else 0


def _cmd_adopt(args: argparse.Namespace) -> int:
    store = _store(args)
    was = store.is_marked()
    sealed = store.adopt()
    for d in sealed:
        print(f"sealed {d.relative_to(store.root)} (wrote {MANIFEST_DIGEST})")
    print(
        f"{store.root}: {'already' if was else 'now'} marked as a store ({STORE_MARKER}); "
        f"{len(sealed)} manifest(s) sealed"
    )
    return 0


def _cmd_bundle(args: argparse.Namespace) -> int:
    from vipra_jax.bundle import write_bundle  # noqa: PLC0415

    entries = write_bundle(_store(args), args.ids, args.out)
    for e in entries:
        print(f"{e.stage}/{e.id}: {e.files} files, {e.bytes / 1e6:.1f} MB")
    print(f"wrote {args.out}: {len(entries)} artifacts, {args.out.stat().st_size / 1e6:.1f} MB")
    return 0


def _cmd_unbundle(args: argparse.Namespace) -> int:
    from vipra_jax.bundle import read_bundle  # noqa: PLC0415

    store = store_from_arg(args.store)
    results = read_bundle(args.file, store)
    for e, how in results:
        print(f"{how} {e.stage}/{e.id}")
    added = sum(how == "added" for _, how in results)
    print(f"{store.root}: {added} added, {len(results) - added} already there (identical)")
    return 0


MAX_ACTION_DIM = 64  # a robot's action vector; the project's is 7 (docs/data_format.md)


def _action_dim_arg(text: str) -> int:
    """`--action-dim N`: 0 (any) or 1..MAX_ACTION_DIM."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number 0..{MAX_ACTION_DIM}, got {text!r}") from None
    if not 0 <= n <= MAX_ACTION_DIM:
        raise argparse.ArgumentTypeError(f"expected 0 (any) or 1..{MAX_ACTION_DIM} numbers per action, got {n}")
    return n


def _cmd_validate(args: argparse.Namespace) -> int:
    from vipra_jax.data import EpisodeError, episode_paths  # noqa: PLC0415 (cv2 import is slow)
    from vipra_jax.data.mcap_io import validate_episode  # noqa: PLC0415

    paths: list[Path] = []
    ok = bad = 0
    for p in map(Path, args.paths):
        try:
            found = episode_paths(p) if p.is_dir() else [p]
        except OSError as e:  # e.g. a name longer than the file system allows
            bad += 1
            print(f"INVALID  {p}: cannot be read ({e.strerror})")
            continue
        if not found:
            bad += 1
            print(f"INVALID  {p}: a directory with no episode files (*.mcap) in it")
        paths += found
    for p in paths:
        try:
            ep = validate_episode(p, action_dim=args.action_dim)
        except EpisodeError as e:
            bad += 1
            print(f"INVALID  {e}")
            continue
        except OSError as e:
            bad += 1
            print(f"INVALID  {p}: cannot be read ({e.strerror})")
            continue
        ok += 1
        h, w = ep.image_hw
        print(
            f"ok       {p}: {ep.num_steps} steps {w}x{h}, task={ep.meta.task!r}, embodiment={ep.meta.embodiment}, "
            f"actions={'yes' if ep.actions is not None else 'no'}, success={ep.meta.success}"
        )
    print(f"{ok} ok, {bad} invalid")
    return 1 if bad or not ok else 0


def _cmd_export(args: argparse.Namespace) -> int:
    from vipra_jax.data.lerobot_export import export_lerobot  # noqa: PLC0415 (cv2 and pyarrow load only here)
    from vipra_jax.data.video_io import IngestError  # noqa: PLC0415

    art = _store(args).find(args.id)
    try:
        export_lerobot(art, args.out, args.version, log=lambda s: print(s, file=sys.stderr))
    except IngestError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(args.out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vipra", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="group", required=True)

    arts = sub.add_parser("artifacts", help="manage the artifact store")
    add_store_arg(arts)
    asub = arts.add_subparsers(dest="cmd", required=True)
    p = asub.add_parser("ls", help="list artifacts")
    p.add_argument("--stage", default=None)
    p.set_defaults(fn=_cmd_ls)
    p = asub.add_parser("show", help="print an artifact's manifest")
    p.add_argument("id")
    p.set_defaults(fn=_cmd_show)
    p = asub.add_parser("verify", help="re-hash payload files against manifests")
    p.add_argument("ids", nargs="*")
    p.set_defaults(fn=_cmd_verify)
    p = asub.add_parser("gc", help="remove dead builds; with --keep N also old unreferenced artifacts")
    p.add_argument("--keep", type=_keep_arg, default=None, help="keep the N >= 1 newest per stage (and their inputs)")
    p.add_argument("--legacy", action="store_true", help="also artifacts built before code versions entered ids")
    p.add_argument("--work", action="store_true", help="also the checkpoints of unfinished (killed) builds")
    p.add_argument("--dry-run", action="store_true")
    p.set_defaults(fn=_cmd_gc)
    p = asub.add_parser("adopt", help=f"mark an existing store made by an older version ({STORE_MARKER})")
    p.set_defaults(fn=_cmd_adopt)
    p = asub.add_parser("bundle", help="the artifacts and every input they use as one file (vipra_jax/bundle.py)")
    p.add_argument("ids", nargs="+", help="artifact ids (prefix, or stage/prefix)")
    p.add_argument("--out", type=Path, required=True, help="the bundle to write (a new file)")
    p.set_defaults(fn=_cmd_bundle)
    p = asub.add_parser("unbundle", help="add a bundle's artifacts to the store (verified, nothing replaced)")
    p.add_argument("file", type=Path)
    p.set_defaults(fn=_cmd_unbundle)

    sub.add_parser("ingest", help="bring outside data in (see `vipra ingest --help`)")
    exp = sub.add_parser("export", help="take artifacts out to other tools")
    esub_x = exp.add_subparsers(dest="cmd", required=True)
    p = esub_x.add_parser("lerobot", help="a videos or demos artifact as a LeRobot dataset")
    p.add_argument("id", help="artifact id (prefix, or stage/prefix)")
    p.add_argument("out", help="output directory (must not exist, or be empty)")
    p.add_argument("--version", choices=("v3.0", "v2.1"), default="v3.0")
    add_store_arg(p)
    p.set_defaults(fn=_cmd_export)
    sub.add_parser("serve", help="serve a policy over websockets (see `vipra serve --help`)")
    sub.add_parser("eval-remote", help="evaluate a served policy closed-loop (see `vipra eval-remote --help`)")
    eps = sub.add_parser("episodes", help="check MCAP episode files")
    esub = eps.add_subparsers(dest="cmd", required=True)
    p = esub.add_parser("validate", help="read and check episode files or directories")
    p.add_argument("paths", nargs="+")
    p.add_argument(
        "--action-dim",
        type=_action_dim_arg,
        default=7,
        help="numbers per action an episode with actions must have (default 7: the project's; 0: any)",
    )
    p.set_defaults(fn=_cmd_validate)
    return parser


def stage_commands() -> dict[str, str]:
    """Subcommand -> stage module: one per module of the stage registry with a command line (in pipeline order),
    and the pipeline."""
    out = {e.module.rpartition(".")[2]: e.module for e in STAGES if _has_main(e.module)}
    return {**out, "pipeline": "stages.pipeline"}


@functools.cache
def _has_main(module: str) -> bool:
    """Whether a module has a command line (`def main`), read from its source so that nothing heavy is imported:
    `stages.evaluate`'s stages are built through `pipeline` and the make targets, not a `main` of their own."""
    spec = importlib.util.find_spec(module)
    return spec is not None and spec.origin is not None and "\ndef main(" in Path(spec.origin).read_text()


def _stage_help(module: str) -> str:
    names = [e.name for e in STAGES if e.module == module]
    return f"build {', '.join(names)} (`python -m {module}`)" if names else f"`python -m {module}`"


def _run_module_main(module: str, prog: str, args: list[str]) -> int:
    """A module's `main`, as `python -m module args` runs it (with `prog` in its usage line)."""
    import inspect  # noqa: PLC0415

    saved = sys.argv
    sys.argv = [prog, *args]
    try:
        fn = importlib.import_module(module).main
        takes_argv = bool(inspect.signature(fn).parameters)  # else it reads sys.argv itself
        return (fn(args) if takes_argv else fn()) or 0
    finally:
        sys.argv = saved


def _run_benchmark(name: str, args: list[str]) -> int:
    """`python benchmarks/<name>.py args`, from this checkout (benchmarks are not installed with the package)."""
    import runpy  # noqa: PLC0415

    script = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    if not script.is_file():
        print(f"error: bench {name}: {script} not found (benchmarks run from a checkout)", file=sys.stderr)
        return 2
    saved, saved_path = sys.argv, list(sys.path)
    sys.argv, sys.path = [str(script), *args], [str(script.parent), *sys.path]  # as `python benchmarks/X.py`
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv, sys.path = saved, saved_path
    return 0


def build_command_parser() -> argparse.ArgumentParser:
    """The top level as `vipra --help` shows it: the store and episode commands and every subcommand that runs
    another command line (a stage, an evaluation, a benchmark), each with its one line."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, module in stage_commands().items():
        sub.add_parser(name, help=_stage_help(module), add_help=False)
    for name, line in EVALS:
        sub.add_parser(name, help=f"{line} (`python -m evals.{name}`)", add_help=False)
    bench = sub.add_parser(
        "bench", help="a benchmark script (`python benchmarks/<name>.py`): " + ", ".join(n for n, _ in BENCHMARKS)
    )
    bench.add_argument("name", choices=[n for n, _ in BENCHMARKS])
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    head, rest = (argv[0], argv[1:]) if argv else ("", [])
    if head == "ingest":  # its own parser: it takes config overrides (--ingest.camera KEY, --preset P)
        from stages import ingest  # noqa: PLC0415 (pyarrow and OpenCV load only for ingesting)

        return ingest.main(rest)
    if head in ("serve", "eval-remote"):
        from stages import serve  # noqa: PLC0415 (JAX and websockets load only for these)

        return (serve.serve_main if head == "serve" else serve.eval_remote_main)(rest)
    if head in stage_commands():
        return _run_module_main(stage_commands()[head], f"vipra {head}", rest)
    if head in dict(EVALS):
        return _run_module_main(f"evals.{head}", f"vipra {head}", rest)
    if head == "bench" and rest and rest[0] in dict(BENCHMARKS):
        return _run_benchmark(rest[0], rest[1:])
    args = build_command_parser().parse_args(argv)
    return run_command(lambda: args.fn(args))


if __name__ == "__main__":
    sys.exit(main())
