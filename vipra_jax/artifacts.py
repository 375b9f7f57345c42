"""Content-addressed artifact store: the contract between stages (docs/artifacts.md).

An artifact is `<root>/<stage>/<id>/` with `manifest.json` and payload files. The id is the first 16 hex digits
of sha256 over the canonical JSON of {stage, schema_version, code_version, config, inputs, seed}, so the same
recipe built by the same code (docs/code_version.md) always lands in the same place and is built once; an
artifact whose manifest has no code version was built before code entered ids and is never loaded or reused.
A build runs in `<root>/.tmp/`, is hashed, fsynced and renamed into place; a per-id lock makes a second
concurrent builder wait and then reuse the first one's result. Loading checks every payload file against the
manifest (size + sha256; the hash is skipped when a file's size and mtime match a record made when it was last
hashed).

A store is a directory marked by a `.vipra-store` file, written when the first build creates it; only a marked
store is ever pruned (`gc`), and `gc` deletes nothing but the store's own bookkeeping and artifacts it can read:
a folder named like an artifact that holds files but no manifest is moved into `.quarantine/`, never deleted.
Beside each manifest lies `manifest.sha256`, the digest of the manifest's bytes, so an edit of the manifest alone
(a metric changed by hand or by a tool) is caught as corruption.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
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
from vipra_jax.registry.stages import make_targets

_STORE_ENV = "VIPRA_ARTIFACTS"  # named in messages; store_env.py reads it

MANIFEST = "manifest.json"
# sha256 of the manifest's bytes, in `sha256sum` format; a manifest with `store_format` >= 2 must have one
MANIFEST_DIGEST = "manifest.sha256"
STORE_FORMAT = 2
# The file that marks a directory as a store (its text says what it is, for whoever finds it)
STORE_MARKER = ".vipra-store"
MARKER_TEXT = (
    "vipra-jax artifact store (docs/artifacts.md). This file marks the directory as one: `vipra artifacts gc` acts\n"
    "only where it is present. Do not copy it into a directory that is not a store.\n"
)
QUARANTINE = ".quarantine"
# Hidden folders the store writes; finding one (or a `<stage>/<16 hex>` folder) means a directory was used as a store
BOOKKEEPING = (".tmp", ".locks", ".verified", ".work", QUARANTINE)
# Errors of the file system rather than the code: reported as one line naming the path, never a traceback
DISK_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG, errno.EIO}
ID_LEN = 16
_ID = re.compile(f"[0-9a-f]{{{ID_LEN}}}")
_HASH_CHUNK = 1 << 20
_STAGE_NAME = re.compile(r"[a-z][a-z0-9_]*")
# `.tmp/` entries the store makes: a build `<stage>-<id>-<8 hex>`, or an old copy `replaced-<stage>-<id>-<8 hex>`
_TMP_ENTRY = re.compile(rf"(replaced-)?([a-z][a-z0-9_]*)-([0-9a-f]{{{ID_LEN}}})-[0-9a-f]{{8}}")


# The make target that builds each stage's artifacts, for error messages.
MAKE_TARGET = make_targets()  # stage -> the make command that builds it (the stage registry's)


class ArtifactError(RuntimeError):
    """A store operation that cannot go ahead (missing artifact, bad id, failed build)."""


class ArtifactCorrupted(ArtifactError):
    """A payload file does not match the manifest; the message names the file."""


class LegacyArtifact(ArtifactError):
    """An artifact built before code versions entered ids: whatever code built it is unknown, so it is never used."""


def disk_error_message(e: OSError, doing: str) -> str:
    """One line for a file-system failure (disk full, read-only store, ...), naming the path and what to do."""
    where = e.filename or "?"
    what = {
        errno.ENOSPC: "no space left on the device; free some space (or use a store on another disk) and run it again",
        errno.EDQUOT: "disk quota exceeded; free some space and run it again",
        errno.EROFS: "the file system is read-only; use a writable store (--store DIR or VIPRA_ARTIFACTS=DIR)",
        errno.EFBIG: "the file is larger than the file system allows",
    }.get(e.errno, f"{e.strerror or e}; check the permissions and the disk")
    return f"{where}: {doing} failed: {what}"


def disk_full_path(e: BaseException) -> str | None:
    """The file named by a disk-full failure that a library raised as something other than OSError (Orbax writes
    checkpoints through TensorStore, which raises `ValueError('RESOURCE_EXHAUSTED: ... local file "…" ... No space
    left on device [os_error_code='28']')`); None for any other exception."""
    text = str(e)
    if not isinstance(e, ValueError) or not ("No space left on device" in text or "os_error_code='28'" in text):
        return None
    m = re.search(r'(?:local file|Failed writing:) "([^"]+)"', text)
    return m.group(1) if m else "?"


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
    return sorted(
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file() and p.name != MANIFEST and not (p.parent == root and p.name == MANIFEST_DIGEST)
    )


def manifest_digest_line(manifest_bytes: bytes) -> str:
    """The text of `manifest.sha256`: what `sha256sum manifest.json` prints, so `sha256sum -c` checks it too."""
    return f"{hashlib.sha256(manifest_bytes).hexdigest()}  {MANIFEST}\n"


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
    """The commit the code came from: `VIPRA_GIT_COMMIT` where a copy's own git metadata is stale (the GPU runner's
    tree travels with the checkout's session-start .git), else `git rev-parse HEAD` beside this file."""
    if os.environ.get("VIPRA_GIT_COMMIT"):
        return os.environ["VIPRA_GIT_COMMIT"]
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


@dataclass
class GcResult:
    """What `Store.gc` removed and moved into quarantine (or would, with `dry_run`), and what it failed to."""

    removed: list[Path]
    quarantined: list[tuple[Path, Path]]  # (where it was, where it went; with dry_run the quarantine folder)
    failed: list[str]  # one line per removal or move that did not happen


class GcFailed(ArtifactError):
    """Some of gc's removals failed (a read-only store, a permission); `.result` says what did happen."""

    def __init__(self, result: GcResult):
        n = len(result.failed)
        super().__init__(f"gc: {n} removal(s) failed (first: {result.failed[0]}); nothing else was touched")
        self.result = result


_PURPOSE = {
    ".tmp": "builds in progress",
    ".locks": "lock files",
    ".verified": "verification records",
    ".work": "checkpoints of training builds",
    QUARANTINE: "quarantined folders",
}


class Store:
    """An artifact store rooted at a directory (created and marked by the first build)."""

    def __init__(self, root: str | os.PathLike[str], *, lock_timeout: float | None = None):
        """`lock_timeout`: seconds to wait for another process's build of the same artifact before giving up
        (None: wait as long as it takes)."""
        if not str(root).strip():  # Path("") is the current directory: never guess a store from an empty name
            raise ArtifactError("store root: an empty path; name the store's directory (--store DIR)")
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise ArtifactError(f"{self.root}: the store root is a file, expected a directory (or a path to create)")
        self.lock_timeout = lock_timeout

    # ---------------------------------------------------------------- the marker
    def is_marked(self) -> bool:
        """Whether the root carries the marker a store gets when it is created (or adopted)."""
        return (self.root / STORE_MARKER).is_file()

    def _used_as_store(self) -> list[str]:
        """A few things in the root that only a store makes: its hidden folders, `<stage>/<16 hex>` folders."""
        if not self.root.is_dir():
            return []
        found = [n for n in BOOKKEEPING if (self.root / n).exists()]
        for sdir in sorted(self.root.iterdir()):
            if len(found) >= 3:
                break
            if _STAGE_NAME.fullmatch(sdir.name) and sdir.is_dir():
                with contextlib.suppress(OSError):
                    found += [f"{sdir.name}/{d.name}/" for d in sorted(sdir.iterdir()) if _ID.fullmatch(d.name)][:1]
        return found[:3]

    def require_root(self) -> None:
        """A command that reads the store needs it to exist (a mistyped --store is not an empty store)."""
        if not self.root.is_dir():
            raise ArtifactError(
                f"{self.root}: no such store (the directory does not exist); check --store or ${_STORE_ENV}"
            )

    def require_marked(self, doing: str) -> None:
        """A command that deletes acts only inside a marked store."""
        self.require_root()
        if not self.is_marked():
            raise ArtifactError(
                f"{self.root}: not marked as an artifact store (no {STORE_MARKER} file), so `{doing}` does nothing "
                f"there; if it is a store made by an older version, mark it: vipra artifacts --store {self.root} adopt"
            )

    def ensure_marked(self) -> None:
        """Make the root a store before a build writes into it: create and mark a missing directory or one that
        was never used as a store; refuse an unmarked one that was (only `adopt` marks an existing store)."""
        if self.is_marked():
            return
        used = self._used_as_store()
        if used:
            raise ArtifactError(
                f"{self.root}: has {', '.join(used)} as a store does, but no {STORE_MARKER} file: if it is a store "
                f"made by an older version, mark it (vipra artifacts --store {self.root} adopt); otherwise build into "
                "another directory (--store DIR)"
            )
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            self._write_marker()
        except OSError as e:
            raise ArtifactError(disk_error_message(e, "creating the store")) from None

    def _write_marker(self) -> None:
        try:
            fd = os.open(self.root / STORE_MARKER, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:  # another process marked it first
            return
        with os.fdopen(fd, "w") as f:
            f.write(MARKER_TEXT)

    def adopt(self) -> list[Path]:
        """Mark an existing directory as a store and write the manifest digest of each readable artifact that has
        none (built before manifests had one); returns those artifacts. Damaged and legacy ones are left as they
        are, for `verify` and `gc --legacy`."""
        self.require_root()
        sealed = []
        try:
            for d in self._artifact_dirs(None):
                if (d / MANIFEST_DIGEST).exists():
                    continue
                try:
                    self._read_manifest(d)
                except ArtifactError:
                    continue
                _write_bytes_synced(d / MANIFEST_DIGEST, manifest_digest_line((d / MANIFEST).read_bytes()).encode())
                sealed.append(d)
            self._write_marker()
        except OSError as e:
            raise ArtifactError(disk_error_message(e, "adopting the store")) from None
        return sealed

    def _bookkeeping_dir(self, name: str) -> Path:
        """One of the store's hidden folders, created if missing; a file in its place is one clear line."""
        d = self.root / name
        if (d.exists() or d.is_symlink()) and not d.is_dir():
            raise ArtifactError(
                f"{d}: a file where the store keeps its {_PURPOSE[name]} (a directory); move it out of the way "
                "and run again"
            )
        if d.is_dir():
            return d
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ArtifactError(disk_error_message(e, f"creating the store's {_PURPOSE[name]} folder")) from None
        return d

    def _quarantine(self, path: Path) -> Path:
        """Move a folder the store cannot account for into `.quarantine/`, where nothing ever deletes it."""
        qdir = self._bookkeeping_dir(QUARANTINE)
        rel = "-".join(path.relative_to(self.root).parts)
        dest = qdir / f"{rel}-{dt.datetime.now(dt.UTC):%Y%m%dT%H%M%SZ}-{uuid.uuid4().hex[:4]}"
        os.rename(path, dest)
        return dest

    # ---------------------------------------------------------------- paths
    def path_of(self, stage: str, id_: str) -> Path:
        return self.root / stage / id_

    def _lock_path(self, stage: str, id_: str) -> Path:
        return self.root / ".locks" / f"{stage}-{id_}.lock"

    def _verified_path(self, stage: str, id_: str) -> Path:
        return self.root / ".verified" / stage / f"{id_}.json"

    def work_path(self, stage: str, id_: str) -> Path:
        """Where a resumable build keeps its checkpoints; keyed by the id, so only the same recipe and code resume."""
        wroot = self.root / ".work"
        if wroot.exists() and not wroot.is_dir():
            raise ArtifactError(
                f"{wroot}: a file where the store keeps its {_PURPOSE['.work']} (a directory); move it out of the way"
            )
        return wroot / stage / id_

    def _tidy_work(self, stage: str, id_: str) -> None:
        """After a failed build: drop the half-written checkpoints (Orbax writes into `*.orbax-checkpoint-tmp*`
        and renames when done) and the work directory itself if nothing else is in it; finished checkpoints stay,
        so the next build resumes from them."""
        wdir = self.root / ".work" / stage / id_
        if not wdir.is_dir():
            return
        with contextlib.suppress(OSError):
            for p in sorted(wdir.rglob("*.orbax-checkpoint-tmp*"), reverse=True):
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
            for p in sorted((q for q in wdir.rglob("*") if q.is_dir()), reverse=True):
                with contextlib.suppress(OSError):
                    p.rmdir()  # only succeeds when empty
            wdir.rmdir()  # (the stage's folder stays: another build of the stage may be creating its own in it)

    def unfinished(self) -> list[Path]:
        """Work directories of builds that stopped before their artifact was made (they resume when rebuilt)."""
        wroot = self.root / ".work"
        if not wroot.is_dir():
            return []
        return [d for d in sorted(wroot.glob("*/*")) if d.is_dir() and not self.exists(d.parent.name, d.name)]

    @contextlib.contextmanager
    def _lock(self, stage: str, id_: str) -> Iterator[None]:
        path = self._bookkeeping_dir(".locks") / f"{stage}-{id_}.lock"
        try:
            f = open(path, "a+")  # noqa: SIM115 (closed by the with below; the open itself is what can fail)
        except OSError as e:
            raise ArtifactError(disk_error_message(e, "taking the build lock")) from None
        with f:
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
            raw = mpath.read_bytes()
        except OSError as e:
            raise ArtifactCorrupted(f"{mpath}: cannot be read ({e.strerror})") from None
        try:
            manifest = json.loads(raw)
        except ValueError as e:  # torn JSON, or bytes that are not UTF-8
            raise ArtifactCorrupted(f"{mpath}: not valid JSON ({e})") from None
        if not isinstance(manifest, dict):
            raise ArtifactCorrupted(f"{mpath}: expected a JSON object, got {type(manifest).__name__}")
        required = ("stage", "id", "schema_version", "config", "inputs", "seed", "files", "metrics", "created")
        for key in required:
            if key not in manifest:
                raise ArtifactCorrupted(f"{mpath}: missing field {key!r}")
        files = manifest["files"]
        if not isinstance(files, dict) or not all(
            isinstance(r, dict) and isinstance(r.get("sha256"), str) and type(r.get("bytes")) is int
            for r in files.values()
        ):
            raise ArtifactCorrupted(f"{mpath}: field 'files': expected {{path: {{sha256, bytes}}}}")
        if not isinstance(manifest["metrics"], dict) or not isinstance(manifest["inputs"], dict):
            raise ArtifactCorrupted(f"{mpath}: fields 'metrics' and 'inputs': expected JSON objects")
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
        except ValueError as e:  # Infinity or NaN in the recipe (json reads them; canonical JSON refuses them)
            raise ArtifactCorrupted(f"{mpath}: the recipe cannot be hashed ({e})") from None
        if recipe_id != manifest["id"]:
            raise ArtifactCorrupted(f"{mpath}: recipe hashes to {recipe_id}, not its id {manifest['id']}")
        if "payload_digest" in manifest and payload_digest(manifest["files"]) != manifest["payload_digest"]:
            raise ArtifactCorrupted(
                f"{mpath}: payload_digest {str(manifest['payload_digest'])[:16]}… is not the digest of its files' "
                f"hashes ({payload_digest(manifest['files'])[:16]}…)"
            )
        self._check_manifest_digest(path, raw, manifest)
        return manifest

    def _check_manifest_digest(self, path: Path, raw: bytes, manifest: Mapping[str, Any]) -> None:
        """The manifest's bytes against `manifest.sha256`: an edit of the manifest alone (a metric, a host, the
        commit; the recipe and file hashes are checked above anyway) does not match. Both files rewritten together
        are not caught: this guards against accidents and careless tools, not against someone forging a store."""
        dpath = path / MANIFEST_DIGEST
        fmt = manifest.get("store_format", 1)
        if type(fmt) is not int:
            raise ArtifactCorrupted(f"{path / MANIFEST}: field 'store_format': expected an int, got {fmt!r}")
        try:
            recorded = dpath.read_text().split()[0] if dpath.is_file() else None
        except (OSError, UnicodeDecodeError, IndexError):
            raise ArtifactCorrupted(f"{dpath}: cannot be read as `<sha256>  {MANIFEST}`") from None
        if recorded is None:
            if fmt >= 2:
                raise ArtifactCorrupted(f"{dpath}: missing (the digest of {MANIFEST}, written by every build)")
            return  # an older manifest, from before manifests had a digest: `adopt` writes one
        actual = hashlib.sha256(raw).hexdigest()
        if recorded != actual:
            raise ArtifactCorrupted(
                f"{path / MANIFEST}: sha256 {actual[:16]}… does not match {MANIFEST_DIGEST} ({recorded[:16]}…): "
                "the manifest was edited after its build"
            )

    def sealed(self, art: Artifact) -> bool:
        """Whether the artifact's manifest has its digest (every build since manifests had one writes it)."""
        return (art.path / MANIFEST_DIGEST).is_file()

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
            records = json.loads(self._verified_path(stage, id_).read_text())
        except (OSError, ValueError):  # none, unreadable or torn: a cache, so the load rehashes
            return {}
        return records if isinstance(records, dict) else {}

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
            damaged = [(d, why) for d, why in self.unreadable() if d.parent.name == stage]
            if damaged:
                d, why = damaged[-1]
                raise ArtifactError(
                    f"{stage}: no usable artifact in {self.root}, {len(damaged)} damaged (last: {why}); rebuild it "
                    f"(make {target}): a build of the same recipe first moves the damaged copy into {QUARANTINE}/"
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
            with contextlib.suppress(ArtifactCorrupted):  # a damaged one is set aside and rebuilt below
                return self.load(stage, id_), False
        self.ensure_marked()
        with self._lock(stage, id_):
            if (final.exists() or final.is_symlink()) and not force:
                try:
                    return self.load(stage, id_), False
                except ArtifactError as e:  # damaged, or a folder without a manifest: kept, but out of the way
                    try:
                        moved = self._quarantine(final)
                    except OSError as oe:
                        raise ArtifactError(disk_error_message(oe, f"moving the damaged {final} aside")) from None
                    print(f"{final}: {e}; moved it to {moved} and building it again", file=sys.stderr)
            tmp_root = self._bookkeeping_dir(".tmp")
            build_dir = tmp_root / f"{stage}-{id_}-{uuid.uuid4().hex[:8]}"
            try:
                build_dir.mkdir()
            except OSError as e:
                raise ArtifactError(disk_error_message(e, f"building {stage}/{id_}")) from None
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
                    "store_format": STORE_FORMAT,
                }
                raw = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False).encode()
                (build_dir / MANIFEST).write_bytes(raw)
                (build_dir / MANIFEST_DIGEST).write_text(manifest_digest_line(raw))
                _fsync_tree(build_dir)
                final.parent.mkdir(parents=True, exist_ok=True)
                if final.exists():  # --force: move the old one aside, then swap in the new one
                    trash = tmp_root / f"replaced-{stage}-{id_}-{uuid.uuid4().hex[:8]}"
                    os.rename(final, trash)
                    os.rename(build_dir, final)
                    shutil.rmtree(trash, ignore_errors=True)
                else:
                    os.rename(build_dir, final)
            except BaseException as e:
                shutil.rmtree(build_dir, ignore_errors=True)
                self._tidy_work(stage, id_)
                if isinstance(e, OSError) and e.errno in DISK_ERRNOS:  # disk full, read-only: one line, no traceback
                    raise ArtifactError(disk_error_message(e, f"building {stage}/{id_}")) from e
                full = disk_full_path(e)
                if full is not None:
                    raise ArtifactError(
                        disk_error_message(
                            OSError(errno.ENOSPC, "No space left on device", full), f"building {stage}/{id_}"
                        )
                    ) from e
                raise
            self._verified_path(stage, id_).unlink(missing_ok=True)
            return self.verify(stage, id_, deep=True), True

    # ---------------------------------------------------------------- maintenance
    def gc(
        self, *, keep: int | None = None, legacy: bool = False, work: bool = False, dry_run: bool = False
    ) -> GcResult:
        """Remove leftovers of dead builds, stale records and, if asked, old artifacts and unfinished builds.

        Only in a marked store, and only what the store itself names: `.tmp/`, `.work/` and `.verified/` entries
        named as the store names them, and artifacts whose manifest it can read. With `keep=N`, each stage keeps
        its N newest artifacts and everything they (transitively) use as inputs; the rest goes. `legacy` removes
        artifacts built before code versions entered ids; `work` the checkpoints of unfinished builds that no live
        process holds (by default only those of finished ones go). A folder named like an artifact that holds
        files but no manifest is moved into `.quarantine/`, never deleted. Every removal is checked: if any fails
        (a read-only store), GcFailed says which after the rest were done.
        """
        if keep is not None and (isinstance(keep, bool) or not isinstance(keep, int) or keep < 1):
            raise ArtifactError(f"gc: keep {keep!r}; expected a count of artifacts per stage (>= 1)")
        self.require_marked("gc")
        doomed: list[Path] = []
        tmp_root = self.root / ".tmp"
        if tmp_root.is_dir():
            for d in sorted(tmp_root.iterdir()):
                m = _TMP_ENTRY.fullmatch(d.name)
                if m and (m.group(1) or self._lock_free(m.group(2), m.group(3))):  # others are not the store's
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
        # folders in a stage's folder without a manifest: a build never leaves one (it renames a finished directory
        # into place), so they cannot be loaded; one with files goes to quarantine (it may be someone's data), an
        # empty tree is removed; damaged manifests stay for `verify`
        stray = [d for d, _ in self.unreadable() if d.is_dir() and not d.is_symlink() and not (d / MANIFEST).exists()]
        move = [d for d in stray if any(p.is_symlink() or not p.is_dir() for p in d.rglob("*"))]
        doomed += [d for d in stray if d not in move]
        wroot = self.root / ".work"
        if wroot.is_dir():
            for d in sorted(wroot.glob("*/*")):
                if not (_STAGE_NAME.fullmatch(d.parent.name) and _ID.fullmatch(d.name)):
                    continue
                finished = self.exists(d.parent.name, d.name)
                if d.is_dir() and (work or finished) and self._lock_free(d.parent.name, d.name):
                    doomed.append(d)
        vroot = self.root / ".verified"
        if vroot.is_dir():
            for rec in sorted(vroot.glob("*/*.json")):
                if not (_STAGE_NAME.fullmatch(rec.parent.name) and _ID.fullmatch(rec.stem)):
                    continue
                if not self.exists(rec.parent.name, rec.stem) or self.path_of(rec.parent.name, rec.stem) in doomed:
                    doomed.append(rec)
        if dry_run:
            return GcResult(doomed, [(d, self.root / QUARANTINE) for d in move], [])
        result = GcResult([], [], [])
        for p in doomed:
            try:
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()
            except FileNotFoundError:  # gone meanwhile (another gc): what was asked holds
                result.removed.append(p)
            except OSError as e:
                result.failed.append(disk_error_message(e, "removing it"))
            else:
                result.removed.append(p)
        for d in move:
            try:
                result.quarantined.append((d, self._quarantine(d)))
            except OSError as e:
                result.failed.append(disk_error_message(e, f"moving {d} into quarantine"))
            except ArtifactError as e:
                result.failed.append(str(e))
        if result.failed:
            raise GcFailed(result)
        return result

    def _lock_free(self, stage: str, id_: str) -> bool:
        """Whether no live process holds the build lock (a lock that cannot be opened counts as held)."""
        path = self._lock_path(stage, id_)
        if not path.exists():
            return True
        try:
            fd = os.open(path, os.O_RDONLY)  # read-only: works on a read-only store too
        except OSError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        finally:
            os.close(fd)  # closing releases the lock
        return True


def _write_bytes_synced(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
