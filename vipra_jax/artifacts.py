"""Content-addressed artifact store: the contract between stages (docs/artifacts.md).

An artifact is `<root>/<stage>/<id>/` with `manifest.json` and payload files. The id is the first 16 hex digits
of sha256 over the canonical JSON of {stage, schema_version, code_version, config, inputs, seed}, so the same
recipe built by the same code (docs/code_version.md) always lands in the same place and is built once; an
artifact whose manifest has no code version was built before code entered ids and is never loaded or reused.
A build runs in `<root>/.tmp/`, is hashed, fsynced and renamed into place; a per-id lock makes a second
concurrent builder wait and then reuse the first one's result. Loading checks every payload file against the
manifest (size + sha256; the hash is skipped when a file's size and mtime match a record made when it was last
hashed).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import hashlib
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vipra_jax.code_version import CodeVersion, CodeVersionError

MANIFEST = "manifest.json"
ID_LEN = 16
_ID = re.compile(f"[0-9a-f]{{{ID_LEN}}}")
_HASH_CHUNK = 1 << 20
_STAGE_NAME = re.compile(r"[a-z][a-z0-9_]*")


# The make target that builds each stage's artifacts, for error messages.
MAKE_TARGET = {
    "videos": "data",
    "demos": "data",
    "labels": "latent",
    "demo_labels": "latent",
    "finetune_visuomotor": "finetune ARGS='--finetune.init visuomotor'",
    "eval_visuomotor": "eval ARGS='--finetune.init visuomotor'",
}


class ArtifactError(RuntimeError):
    """A store operation that cannot go ahead (missing artifact, bad id, failed build)."""


class ArtifactCorrupted(ArtifactError):
    """A payload file does not match the manifest; the message names the file."""


class LegacyArtifact(ArtifactError):
    """An artifact built before code versions entered ids: whatever code built it is unknown, so it is never used."""


def legacy_message(path: Path, stage: str) -> str:
    return (
        f"{path}: built before code versions entered artifact ids (no 'code_version' in its {MANIFEST}), so the "
        f"code that built it is unknown and it is never reused; rebuild it (make {MAKE_TARGET.get(stage, stage)}) "
        "and remove old ones with `vipra artifacts gc --legacy`"
    )


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: one text per value, the basis of ids."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def artifact_id(
    stage: str,
    schema_version: int,
    config: Mapping[str, Any],
    inputs: Mapping[str, str],
    seed: int,
    *,
    code_version: str,
) -> str:
    """Deterministic id of the artifact a stage would build from this recipe with this code."""
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ArtifactError(f"seed: expected an int, got {seed!r}")
    if not isinstance(code_version, str) or not re.fullmatch(r"[0-9a-f]{16}", code_version):
        raise ArtifactError(f"code_version: expected 16 hex digits, got {code_version!r}")
    recipe = {
        "stage": stage,
        "schema_version": schema_version,
        "code_version": code_version,
        "config": config,
        "inputs": dict(inputs),
        "seed": seed,
    }
    return hashlib.sha256(canonical_json(recipe).encode()).hexdigest()[:ID_LEN]


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_HASH_CHUNK):
            h.update(block)
    return h.hexdigest()


def _payload_files(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p.name != MANIFEST)


def payload_digest(files: Mapping[str, Mapping[str, Any]]) -> str:
    """One hash over all payload hashes: equal digests mean byte-identical payloads."""
    return hashlib.sha256(canonical_json({k: v["sha256"] for k, v in files.items()}).encode()).hexdigest()


def _fsync_tree(root: Path) -> None:
    for p in sorted(root.rglob("*"), reverse=True):
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    fd = os.open(root, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def host_info() -> dict[str, str]:
    info = {"hostname": platform.node(), "machine": platform.machine(), "python": platform.python_version()}
    jax = sys.modules.get("jax")  # only if the stage already uses it: the store itself never imports jax
    if jax is not None:
        with contextlib.suppress(Exception):
            dev = jax.devices()[0]
            info["device"] = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    return info


@dataclass(frozen=True)
class Artifact:
    """A verified, immutable artifact on disk."""

    path: Path
    manifest: Mapping[str, Any]

    @property
    def id(self) -> str:
        return self.manifest["id"]

    @property
    def stage(self) -> str:
        return self.manifest["stage"]

    @property
    def config(self) -> Mapping[str, Any]:
        return self.manifest["config"]

    @property
    def inputs(self) -> Mapping[str, str]:
        return self.manifest["inputs"]

    @property
    def seed(self) -> int:
        return self.manifest["seed"]

    @property
    def code(self) -> CodeVersion:
        return CodeVersion.from_record(self.manifest["code"])

    @property
    def metrics(self) -> Mapping[str, Any]:
        return self.manifest["metrics"]

    @property
    def files(self) -> list[str]:
        return sorted(self.manifest["files"])

    def file(self, rel: str) -> Path:
        if rel not in self.manifest["files"]:
            raise ArtifactError(f"{self.stage}/{self.id}: no payload file {rel!r}; it has {self.files[:10]}")
        return self.path / rel


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


class Store:
    """An artifact store rooted at a directory (created on first build)."""

    def __init__(self, root: str | os.PathLike[str], *, lock_timeout: float | None = None):
        """`lock_timeout`: seconds to wait for another process's build of the same artifact before giving up
        (None: wait as long as it takes)."""
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise ArtifactError(f"{self.root}: the store root is a file, expected a directory (or a path to create)")
        self.lock_timeout = lock_timeout

    # ---------------------------------------------------------------- paths
    def path_of(self, stage: str, id_: str) -> Path:
        return self.root / stage / id_

    def _lock_path(self, stage: str, id_: str) -> Path:
        return self.root / ".locks" / f"{stage}-{id_}.lock"

    def _verified_path(self, stage: str, id_: str) -> Path:
        return self.root / ".verified" / stage / f"{id_}.json"

    def work_path(self, stage: str, id_: str) -> Path:
        """Where a resumable build keeps its checkpoints; keyed by the id, so only the same recipe and code resume."""
        return self.root / ".work" / stage / id_

    def unfinished(self) -> list[Path]:
        """Work directories of builds that stopped before their artifact was made (they resume when rebuilt)."""
        wroot = self.root / ".work"
        if not wroot.is_dir():
            return []
        return [d for d in sorted(wroot.glob("*/*")) if d.is_dir() and not self.exists(d.parent.name, d.name)]

    @contextlib.contextmanager
    def _lock(self, stage: str, id_: str) -> Iterator[None]:
        path = self._lock_path(stage, id_)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a+") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released when the file closes, also if the process dies
            except BlockingIOError:
                self._wait_for_lock(f, f"{stage}/{id_}", path)
            try:
                f.seek(0)
                f.truncate()
                f.write(f"pid {os.getpid()} on {platform.node()} since {_now()}\n")  # who holds it, for waiters
                f.flush()
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def _wait_for_lock(self, f, what: str, path: Path) -> None:
        """Block on a held lock, saying who holds it and since when; give up after `lock_timeout` seconds."""
        holder = Path(path).read_text().strip() or "another process"
        limit = "" if self.lock_timeout is None else f" (giving up after {self.lock_timeout:g} s)"
        print(f"waiting for {what}: being built by {holder}{limit}", file=sys.stderr)
        t0 = time.monotonic()
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                if self.lock_timeout is not None and time.monotonic() - t0 >= self.lock_timeout:
                    raise ArtifactError(
                        f"{what}: still being built by {holder} after {self.lock_timeout:g} s of waiting "
                        f"(lock {path}); try again later or raise the lock timeout"
                    ) from None
                time.sleep(0.2)

    # ---------------------------------------------------------------- reading
    def exists(self, stage: str, id_: str) -> bool:
        return (self.path_of(stage, id_) / MANIFEST).is_file()

    def _read_manifest(self, path: Path) -> dict[str, Any]:
        mpath = path / MANIFEST
        if not mpath.is_file():
            raise ArtifactError(f"{path}: no {MANIFEST}; not an artifact (or an unfinished build)")
        try:
            manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise ArtifactCorrupted(f"{mpath}: not valid JSON ({e})") from None
        required = ("stage", "id", "schema_version", "config", "inputs", "seed", "files", "metrics", "created")
        for key in required:
            if key not in manifest:
                raise ArtifactCorrupted(f"{mpath}: missing field {key!r}")
        if manifest["id"] != path.name or manifest["stage"] != path.parent.name:
            raise ArtifactCorrupted(f"{mpath}: names {manifest['stage']}/{manifest['id']} but lies at {path}")
        if "code_version" not in manifest and "code" not in manifest:
            raise LegacyArtifact(legacy_message(path, manifest["stage"]))
        try:
            code = CodeVersion.from_record(manifest["code"])
            if code.version != manifest["code_version"]:
                raise CodeVersionError(f"code_version {manifest['code_version']} but the record is {code.version}")
            recipe_id = artifact_id(
                manifest["stage"],
                manifest["schema_version"],
                manifest["config"],
                manifest["inputs"],
                manifest["seed"],
                code_version=manifest["code_version"],
            )
        except (KeyError, TypeError, AttributeError, CodeVersionError, ArtifactError) as e:
            raise ArtifactCorrupted(f"{mpath}: field 'code' or 'code_version': {e}") from None
        if recipe_id != manifest["id"]:
            raise ArtifactCorrupted(f"{mpath}: recipe hashes to {recipe_id}, not its id {manifest['id']}")
        if "payload_digest" in manifest and payload_digest(manifest["files"]) != manifest["payload_digest"]:
            raise ArtifactCorrupted(
                f"{mpath}: payload_digest {str(manifest['payload_digest'])[:16]}… is not the digest of its files' "
                f"hashes ({payload_digest(manifest['files'])[:16]}…)"
            )
        return manifest

    def verify(self, stage: str, id_: str, *, deep: bool = True) -> Artifact:
        """Check every payload file (hash each one if `deep`; else trust records of an unchanged size, mtime, ctime
        and inode, which a byte flipped with its mtime restored does not keep)."""
        path = self.path_of(stage, id_)
        manifest = self._read_manifest(path)
        files: Mapping[str, Mapping[str, Any]] = manifest["files"]
        cache = {} if deep else self._read_verified(stage, id_)
        fresh: dict[str, list[Any]] = {}
        for rel, rec in files.items():
            fpath = path / rel
            try:
                st = fpath.stat()
            except FileNotFoundError:
                raise ArtifactCorrupted(f"{fpath}: payload file is missing (listed in {MANIFEST})") from None
            if st.st_size != rec["bytes"]:
                raise ArtifactCorrupted(f"{fpath}: {st.st_size} bytes, manifest says {rec['bytes']}")
            # size, mtime, ctime and inode: an edit with its mtime restored still moves the ctime (which no
            # unprivileged process can set) and a replaced file has another inode, so either rehashes
            stamp = [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]
            seen = cache.get(rel)
            if seen == [*stamp, rec["sha256"]]:
                fresh[rel] = seen
                continue
            digest = sha256_file(fpath)
            if digest != rec["sha256"]:
                raise ArtifactCorrupted(
                    f"{fpath}: sha256 {digest[:16]}… does not match the manifest's {rec['sha256'][:16]}…"
                )
            fresh[rel] = [*stamp, digest]
        extra = sorted(set(_payload_files(path)) - set(files))
        if extra:
            raise ArtifactCorrupted(f"{path / extra[0]}: file not in {MANIFEST} ({len(extra)} unlisted)")
        if fresh != cache:
            self._write_verified(stage, id_, fresh)
        return Artifact(path, manifest)

    def load(self, stage: str, id_: str) -> Artifact:
        """A verified artifact; raises ArtifactError if it does not exist, ArtifactCorrupted if it is damaged."""
        if not self.exists(stage, id_):
            known = [a.id for a in self.list(stage)]
            raise ArtifactError(f"{stage}/{id_}: no such artifact in {self.root} (have: {known[:8] or 'none'})")
        return self.verify(stage, id_, deep=False)

    def _read_verified(self, stage: str, id_: str) -> dict[str, list[Any]]:
        try:
            return json.loads(self._verified_path(stage, id_).read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def _write_verified(self, stage: str, id_: str, records: Mapping[str, list[Any]]) -> None:
        """Record a verification (a cache of hashes); a store this process cannot write keeps no record."""
        path = self._verified_path(stage, id_)
        tmp = path.with_suffix(f".{uuid.uuid4().hex}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(records))
            os.replace(tmp, path)
        except OSError:  # read-only: the next load verifies again
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)

    def _artifact_dirs(self, stage: str | None) -> Iterator[Path]:
        if not self.root.is_dir():
            return
        stages = (
            [stage]
            if stage
            else sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))
        )
        for s in stages:
            sdir = self.root / s
            if sdir.is_dir():
                yield from (d for d in sorted(sdir.iterdir()) if (d / MANIFEST).is_file())

    def list(self, stage: str | None = None) -> list[Artifact]:
        """All usable artifacts (manifest read, payload not verified), oldest first; legacy ones are not listed."""
        out = []
        for d in self._artifact_dirs(stage):
            with contextlib.suppress(ArtifactError):
                out.append(Artifact(d, self._read_manifest(d)))
        return sorted(out, key=lambda a: (a.manifest["created"], a.stage, a.id))

    def unreadable(self) -> list[tuple[Path, str]]:
        """Directories where artifacts live that cannot be read as one, with why: no manifest, or a manifest that
        is torn, edited or names another place (legacy artifacts are `legacy`'s)."""
        out: list[tuple[Path, str]] = []
        if not self.root.is_dir():
            return out
        for sdir in sorted(p for p in self.root.iterdir() if p.is_dir() and not p.name.startswith(".")):
            for d in sorted(sdir.iterdir()):
                if not _ID.fullmatch(d.name):  # only what is named like an artifact: other folders are not ours
                    continue
                if not d.is_dir():
                    out.append((d, "not a directory (an artifact is a directory with a manifest.json)"))
                    continue
                try:
                    self._read_manifest(d)
                except LegacyArtifact:
                    continue
                except ArtifactError as e:
                    out.append((d, str(e)))
        return out

    def legacy(self, stage: str | None = None) -> list[Path]:
        """Artifacts built before code versions entered ids (never loaded or reused), by path."""
        out = []
        for d in self._artifact_dirs(stage):
            try:
                self._read_manifest(d)
            except LegacyArtifact:
                out.append(d)
            except ArtifactError:
                pass
        return out

    def latest(self, stage: str) -> Artifact:
        found = self.list(stage)
        if not found:
            target = MAKE_TARGET.get(stage, stage)
            old = self.legacy(stage)
            note = (
                f" ({len(old)} older one(s) there were built before code versions entered ids and are never reused)"
                if old
                else ""
            )
            raise ArtifactError(f"{stage}: no artifact in {self.root}{note}; build it first (make {target})")
        return self.load(stage, found[-1].id)

    def find(self, prefix: str, *, verify: bool = True) -> Artifact:
        """The one artifact whose id starts with `prefix` (or `stage/prefix`), across stages."""
        stage, _, pre = prefix.rpartition("/")
        matches = [a for a in self.list(stage or None) if a.id.startswith(pre)]
        if not matches:
            old = [d for d in self.legacy(stage or None) if d.name.startswith(pre)]
            if len(old) == 1:
                raise LegacyArtifact(legacy_message(old[0], old[0].parent.name))
            raise ArtifactError(f"{prefix}: no artifact id starts with this in {self.root}")
        if len(matches) > 1:
            raise ArtifactError(f"{prefix}: ambiguous, matches {[f'{a.stage}/{a.id}' for a in matches]}")
        return self.load(matches[0].stage, matches[0].id) if verify else matches[0]

    # ---------------------------------------------------------------- building
    def build(
        self,
        stage: str,
        schema_version: int,
        config: Mapping[str, Any],
        inputs: Mapping[str, Artifact],
        seed: int,
        produce: Callable[[Path], Mapping[str, Any]],
        *,
        code: CodeVersion,
        force: bool = False,
    ) -> tuple[Artifact, bool]:
        """Build (or reuse) the artifact for this recipe and code; returns (artifact, built).

        `produce(build_dir)` writes the payload into an empty directory and returns metrics (JSON values).
        `code` is the version of the code `produce` runs: it is part of the id and recorded in the manifest.
        A cache hit returns the existing artifact without calling it, unless `force`.
        """
        if not _STAGE_NAME.fullmatch(stage):
            raise ArtifactError(f"stage: {stage!r} is not a valid stage name (lowercase letters, digits, _)")
        input_ids = {role: a.id for role, a in inputs.items()}
        id_ = artifact_id(stage, schema_version, config, input_ids, seed, code_version=code.version)
        final = self.path_of(stage, id_)
        if self.exists(stage, id_) and not force:  # finished artifacts are immutable: a hit needs no lock
            return self.load(stage, id_), False
        with self._lock(stage, id_):
            if self.exists(stage, id_) and not force:
                return self.load(stage, id_), False
            tmp_root = self.root / ".tmp"
            tmp_root.mkdir(parents=True, exist_ok=True)
            build_dir = tmp_root / f"{stage}-{id_}-{uuid.uuid4().hex[:8]}"
            build_dir.mkdir()
            try:
                t0 = time.perf_counter()
                metrics = dict(produce(build_dir) or {})
                metrics.setdefault("build_seconds", round(time.perf_counter() - t0, 3))
                files = {}
                for rel in _payload_files(build_dir):
                    p = build_dir / rel
                    files[rel] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
                from vipra_jax import __version__  # noqa: PLC0415 (avoid an import cycle at module load)

                manifest = {
                    "stage": stage,
                    "id": id_,
                    "schema_version": schema_version,
                    "code_version": code.version,
                    "code": code.record(),
                    "config": config,
                    "inputs": input_ids,
                    "seed": seed,
                    "package_version": __version__,
                    "git_commit": _git_commit(),
                    "created": dt.datetime.now(dt.UTC).isoformat(timespec="microseconds"),
                    "files": files,
                    "payload_digest": payload_digest(files),
                    "metrics": metrics,
                    "host": host_info(),
                }
                (build_dir / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False))
                _fsync_tree(build_dir)
                final.parent.mkdir(parents=True, exist_ok=True)
                if final.exists():  # --force: move the old one aside, then swap in the new one
                    trash = tmp_root / f"replaced-{stage}-{id_}-{uuid.uuid4().hex[:8]}"
                    os.rename(final, trash)
                    os.rename(build_dir, final)
                    shutil.rmtree(trash, ignore_errors=True)
                else:
                    os.rename(build_dir, final)
            except BaseException:
                shutil.rmtree(build_dir, ignore_errors=True)
                raise
            self._verified_path(stage, id_).unlink(missing_ok=True)
            return self.verify(stage, id_, deep=True), True

    # ---------------------------------------------------------------- maintenance
    def gc(
        self, *, keep: int | None = None, legacy: bool = False, work: bool = False, dry_run: bool = False
    ) -> list[Path]:
        """Remove leftovers of dead builds, stale records and, if asked, old artifacts and unfinished builds.

        With `keep=N`, each stage keeps its N newest artifacts and everything they (transitively) use as
        inputs; the rest goes. `legacy` removes artifacts built before code versions entered ids; `work` the
        checkpoints of unfinished builds that no live process holds (by default only those of finished ones
        go). Returns the paths removed (or that would be, with `dry_run`).
        """
        if keep is not None and (isinstance(keep, bool) or not isinstance(keep, int) or keep < 1):
            raise ArtifactError(f"gc: keep {keep!r}; expected a count of artifacts per stage (>= 1)")
        doomed: list[Path] = []
        tmp_root = self.root / ".tmp"
        if tmp_root.is_dir():
            for d in sorted(tmp_root.iterdir()):
                parts = d.name.split("-")
                if d.name.startswith("replaced-") or len(parts) < 3 or self._lock_free(parts[0], parts[1]):
                    doomed.append(d)
        arts = self.list()
        if keep is not None:
            by_id = {a.id: a for a in arts}
            live: set[str] = set()
            stack = [a.id for s in {a.stage for a in arts} for a in self.list(s)[-keep:]]
            while stack:
                i = stack.pop()
                if i in live or i not in by_id:
                    continue
                live.add(i)
                stack.extend(by_id[i].inputs.values())
            doomed += [a.path for a in arts if a.id not in live]
        if legacy:
            doomed += self.legacy()
        # directories in a stage's folder without a manifest: a build never leaves one (it renames a finished
        # directory into place), so they are debris and can never be loaded; damaged manifests stay for `verify`
        doomed += [d for d, _ in self.unreadable() if d.is_dir() and not (d / MANIFEST).exists()]
        wroot = self.root / ".work"
        if wroot.is_dir():
            for d in sorted(wroot.glob("*/*")):
                finished = self.exists(d.parent.name, d.name)
                if d.is_dir() and (work or finished) and self._lock_free(d.parent.name, d.name):
                    doomed.append(d)
        vroot = self.root / ".verified"
        if vroot.is_dir():
            for rec in sorted(vroot.rglob("*.json")):
                if not self.exists(rec.parent.name, rec.stem) or self.path_of(rec.parent.name, rec.stem) in doomed:
                    doomed.append(rec)
        if not dry_run:
            for p in doomed:
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
        return doomed

    def _lock_free(self, stage: str, id_: str) -> bool:
        path = self._lock_path(stage, id_)
        if not path.exists():
            return True
        with open(path, "a+") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return False
            fcntl.flock(f, fcntl.LOCK_UN)
            return True
