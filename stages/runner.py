"""The shared stage runner: resolve inputs, build or reuse the artifact, report progress.

A stage module defines `run(cfg, inputs, seed) -> Payload`, a pure function of the config it reads, its input
artifacts and the seed, and `STAGE = Stage(...)` naming those, plus `main = STAGE.main`. The runner does all the IO:
it picks the input artifacts (the ids given, or else the latest of each producing stage that today's code built),
asks the store for the artifact id, and only on a miss (or `--force`) calls `run` and writes its payload into the
build directory. A stage's code version (docs/code_version.md) is taken when its `Stage` is made, that is when its
module is imported, and is part of every id it builds.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from vipra_jax import code_version as code_lib
from vipra_jax import config as config_lib
from vipra_jax import config_cli
from vipra_jax.artifacts import MAKE_TARGET, MANIFEST, MANIFEST_DIGEST, Artifact, ArtifactError, Store, artifact_id
from vipra_jax.code_version import CodeVersion
from vipra_jax.config import Config, ConfigError
from vipra_jax.data.episode import EpisodeError
from vipra_jax.store_env import (  # noqa: F401 (stages' CLIs use them)
    DEFAULT_STORE_ENV,
    add_store_arg,
    command_prog,
    default_store,
    run_command,
    store_from_arg,
)

FileContent = bytes | Callable[[Path], None]


@dataclass(frozen=True)
class Payload:
    """What `run` returns: files (bytes, or a writer called with the destination path) and metrics."""

    files: Mapping[str, FileContent]
    metrics: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    name: str
    schema_version: int
    # The config this stage reads, and only that enters its artifact id: sections (`data`), parts (`pretrain.model`)
    # or keys (`latent.model.code_grid`); their `runtime` parts never do (config.hashed).
    reads: tuple[str, ...]
    inputs: Mapping[str, str]  # role -> name of the producing stage
    run: Callable[..., Payload]  # run(cfg, inputs, seed) or, when resumable, run(cfg, inputs, seed, work_dir=...)
    doc: str = ""
    # A resumable stage (training) gets a work directory that outlives a killed build, keyed by the artifact id,
    # for its checkpoints; the runner removes it once the artifact is built.
    resumable: bool = False
    # Input roles that may be left out (a report over whichever evaluations exist); they are never resolved to
    # the latest artifact, only taken when given, and only the given ones enter the artifact id.
    optional: tuple[str, ...] = ()
    # The code `run` executes: its module and the package modules that module imports, hashed when the Stage is
    # made (at import, so an edit made while a pipeline runs is not mistaken for the code it runs).
    code: CodeVersion = field(init=False, repr=False, compare=False)
    # Keys inside `reads` that `run` does not read (the LAM is trained without `latent.label_batch`).
    excludes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "code", code_lib.of_module(self.run.__module__))
        for key in (*self.reads, *self.excludes):
            parts = key.split(".")
            try:
                types = [config_lib.key_type(".".join(parts[: i + 1])) for i in range(len(parts))]
            except ConfigError as e:
                raise ConfigError(f"stage {self.name}: reads {e}") from None
            if any(isinstance(t, type) and issubclass(t, config_lib.Runtime) for t in types):
                raise ConfigError(f"stage {self.name}: reads {key}: a runtime part never enters an artifact id")
        outside = [k for k in self.excludes if not any(k.startswith(f"{r}.") for r in self.reads)]
        if outside:
            raise ConfigError(f"stage {self.name}: excludes {outside} lie outside what it reads {list(self.reads)}")
        stray = [r for r in self.optional if r not in self.inputs]
        if stray:
            raise ConfigError(f"stage {self.name}: optional roles {stray} are not inputs {list(self.inputs)}")

    def config_of(self, cfg: Config) -> dict[str, Any]:
        """The config this stage's artifact id covers (and its manifest keeps)."""
        return config_lib.hashed(cfg, self.reads, self.excludes)

    def main(self, argv: Sequence[str] | None = None) -> int:
        return main([self], argv)


def latest_built_by_this_code(
    store: Store, producer: str, role: str, log: Callable[[str], None] = lambda s: None
) -> Artifact:
    """The newest artifact of `producer` whose code version is today's code of the module that built it.

    Newer artifacts built by other code are passed over (and said so); when there is none built by this code the
    error names the modules that changed, so an input is never silently taken from other code.
    """
    arts = store.list(producer)
    if not arts:
        return store.latest(producer)  # raises, naming the make target (and any legacy artifacts)
    now: dict[str, CodeVersion | None] = {}
    for skipped, art in enumerate(reversed(arts)):
        module = art.code.module
        if module not in now:
            now[module] = code_lib.current(module)
        if now[module] is not None and now[module].version == art.code.version:
            if skipped:
                log(f"input {role}: passed over {skipped} newer {producer} artifact(s) built by other code")
            return store.load(producer, art.id)
    newest = arts[-1]
    today = now[newest.code.module]
    what = (
        f"{', '.join(code_lib.changed(newest.code, today)[:6])} changed since"
        if today is not None
        else f"its module {newest.code.module} is not found"
    )
    raise ArtifactError(
        f"{producer}: no artifact in {store.root} was built by this code (the newest, {newest.id}: {what}); "
        f"rebuild it (make {MAKE_TARGET.get(producer, producer)}) or name one: --input {role}={newest.id}"
    )


def resolve_inputs(
    stage: Stage,
    store: Store,
    chosen: Mapping[str, str | Artifact] | None = None,
    log: Callable[[str], None] = lambda s: None,
) -> dict[str, Artifact]:
    """Each input role as an artifact: the given one (object, id or id prefix, any code), or else the producer's
    latest built by today's code."""
    chosen = dict(chosen or {})
    unknown = sorted(set(chosen) - set(stage.inputs))
    if unknown:
        raise ArtifactError(
            f"--input {unknown[0]}: stage {stage.name} has no such input; its inputs: "
            f"{', '.join(stage.inputs) or 'none'}"
        )
    out = {}
    for role, producer in stage.inputs.items():
        if role in stage.optional and role not in chosen:
            continue
        ref = chosen.get(role, "latest")
        if isinstance(ref, Artifact):
            art = ref
        elif ref == "latest":
            art = latest_built_by_this_code(store, producer, role, log)
        else:
            art = store.find(f"{producer}/{ref}")
        if art.stage != producer:
            raise ArtifactError(f"--input {role}: expected an artifact of stage {producer}, got {art.stage}/{art.id}")
        out[role] = art
    return out


def _write_payload(payload: Payload, build_dir: Path) -> None:
    if not isinstance(payload, Payload):
        raise ArtifactError(f"run returned {type(payload).__name__}, expected a Payload")
    for rel, content in payload.files.items():
        pure = PurePosixPath(rel)
        if pure.is_absolute() or ".." in pure.parts or not pure.parts or rel in (MANIFEST, MANIFEST_DIGEST):
            raise ArtifactError(f"payload file {rel!r}: expected a relative path inside the artifact")
        dest = build_dir / pure
        dest.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes | bytearray):
            dest.write_bytes(content)
        else:
            content(dest)


SEED_MAX = 2**32 - 1  # a JAX PRNG key and numpy's generators take seeds of 32 bits


def training_seed(train_seed: int, seed: int) -> int:
    """The seed a policy's training draws from: `finetune.train_seed`, or the chain's `--seed` where that is -1."""
    return seed if train_seed < 0 else train_seed


def seed_arg(text: str) -> int:
    """`--seed`: an integer from 0 to 2**32 - 1 (argparse turns the refusal into one line naming the flag)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer from 0 to {SEED_MAX}, got {text!r}") from None
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"expected an integer from 0 to {SEED_MAX}, got {value}")
    return value


def build(
    stage: Stage,
    cfg: Config,
    seed: int,
    store: Store,
    inputs: Mapping[str, str | Artifact] | None = None,
    *,
    force: bool = False,
    log: Callable[[str], None] = lambda s: print(s, file=sys.stderr),
) -> Artifact:
    """Build (or reuse) `stage`'s artifact for this config, inputs and seed."""
    resolved = resolve_inputs(stage, store, inputs, log)
    input_ids = {r: a.id for r, a in resolved.items()}
    id_ = artifact_id(
        stage.name, stage.schema_version, stage.config_of(cfg), input_ids, seed, code_version=stage.code.version
    )
    work_dir = store.work_path(stage.name, id_)

    def produce(build_dir: Path) -> Mapping[str, Any]:
        names = ", ".join(f"{r}={a.stage}/{a.id}" for r, a in resolved.items()) or "no inputs"
        log(f"[{stage.name}] building (preset {cfg.preset}, seed {seed}, code {stage.code.version}, {names})")
        if stage.resumable:
            if force and work_dir.exists():  # --force means from scratch, not from an old run's checkpoints
                shutil.rmtree(work_dir)
            work_dir.mkdir(parents=True, exist_ok=True)
            payload = stage.run(cfg, resolved, seed, work_dir=work_dir)
        else:
            payload = stage.run(cfg, resolved, seed)
        _write_payload(payload, build_dir)
        return payload.metrics

    art, built = store.build(
        stage.name, stage.schema_version, stage.config_of(cfg), resolved, seed, produce, code=stage.code, force=force
    )
    if built:
        if stage.resumable:
            shutil.rmtree(work_dir, ignore_errors=True)
        log(f"[{stage.name}] built {art.id} in {art.metrics['build_seconds']:.1f}s -> {art.path}")
    else:
        log(f"[{stage.name}] cache hit {art.id} -> {art.path} (use --force to rebuild)")
    return art


def _parse_inputs(pairs: Sequence[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        role, eq, ref = pair.partition("=")
        if not eq or not role or not ref:
            raise ArtifactError(f"--input {pair!r}: expected ROLE=ID (or ROLE=latest)")
        out[role] = ref
    return out


def main(stages: Sequence[Stage], argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """Command line of a stage module: `python -m stages.<name> --preset tiny --seed 0 [--section.key value ...]`.

    A module may build several artifacts (collect builds `videos` and `demos`): they are built in order, all from
    the same config, seed and store.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    names = ", ".join(s.name for s in stages)
    reads = sorted({key for s in stages for key in s.reads})
    roles = sorted({r for s in stages for r in s.inputs})

    def body() -> int:
        cfg, rest = config_cli.parse_args(argv)
        sections = sorted({key.partition(".")[0] for key in reads}, key=config_lib.SECTIONS.index)
        parser = argparse.ArgumentParser(
            prog=command_prog(prog or f"python -m stages.{stages[0].name}"),
            description=" ".join(s.doc for s in stages if s.doc) or f"Build the {names} artifact(s).",
            formatter_class=argparse.RawDescriptionHelpFormatter,
            epilog="Config: --preset {tiny,cpu,small,paper} and dotted overrides at any depth, e.g. --latent.optim.lr "
            f"3e-4. Config read: {', '.join(reads)}. The keys of those sections, with the defaults of preset "
            f"{cfg.preset} (--preset P --help shows P's):\n" + config_cli.key_help(cfg, sections),
        )
        parser.add_argument("--seed", type=seed_arg, default=0, help="PRNG seed (part of the artifact id); default 0")
        add_store_arg(parser)
        parser.add_argument("--force", action="store_true", help="rebuild even if the artifact exists")
        parser.add_argument(
            "--input",
            action="append",
            default=[],
            metavar="ROLE=ID",
            help=f"input artifact by id (default: latest); roles: {', '.join(roles) or 'none'}",
        )
        parser.add_argument(
            "--lock-timeout",
            type=float,
            default=None,
            metavar="S",
            help="give up after S seconds waiting for another process's build of the same artifact (default: wait)",
        )
        parser.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
        parser.add_argument(
            "--print-code", action="store_true", help="print the code version and the modules it covers, and exit"
        )
        args = parser.parse_args(rest)
        if args.print_config:
            import json  # noqa: PLC0415

            print(
                json.dumps(
                    {s.name: s.config_of(cfg) for s in stages} if len(stages) > 1 else stages[0].config_of(cfg),
                    indent=2,
                )
            )
            return 0
        if args.print_code:
            import json  # noqa: PLC0415

            print(json.dumps({s.name: s.code.record() for s in stages}, indent=2))
            return 0
        store = store_from_arg(args.store, lock_timeout=args.lock_timeout)
        chosen = _parse_inputs(args.input)
        unknown = sorted(set(chosen) - set(roles))
        if unknown:
            raise ArtifactError(f"--input {unknown[0]}: no such input; inputs: {', '.join(roles) or 'none'}")
        arts = [
            build(s, cfg, args.seed, store, {r: chosen[r] for r in s.inputs if r in chosen}, force=args.force)
            for s in stages
        ]
        for art in arts:
            print(art.path)
        return 0

    return run_command(body, EpisodeError)
