"""Artifacts moved between stores as one file: a bundle is an uncompressed tar of finished artifact folders.

`write_bundle(store, refs, out)` takes the named artifacts and every input they use, transitively (a bundle of a
pretrain artifact holds the videos, LAM, labels, tokenizer and image tokens it was built from), re-hashes each
payload file against its manifest, and writes `bundle.json` (what the bundle holds) then each folder's manifest,
manifest digest and payload, in a fixed order with fixed metadata, so the same artifacts give the same bytes.
`read_bundle(tar, store)` adds them to another store: each folder is unpacked into the store's `.tmp/`, verified
there (manifest digest, every payload file's size and sha256, no file the manifest does not list) and renamed into
place; an artifact the store already has is kept if its manifest is the bundle's, and is an error otherwise.
Nothing in the store is overwritten. Ids name recipe and code, so a bundled upstream is reused by a build only
where the receiving checkout's code versions of those stages are the sender's.

Why: a GPU lease starts on a bare machine, and a chain's upstream (collect, LAM, tokenizer, pretraining) is half of
its time there; brought in as a bundle (in verified parts, `benchmarks/carry_parts.py`), every lease can spend
its time on finetunes and evaluations of the same data draw (docs/gpu.md).
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import tarfile
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from vipra_jax.artifacts import MANIFEST, MANIFEST_DIGEST, Artifact, ArtifactError, Store, disk_error_message

FORMAT = "vipra-bundle/1"
INDEX = "bundle.json"
_MEMBER = re.compile(r"([a-z][a-z0-9_]*/[0-9a-f]{16})/(.+)")


class BundleError(ArtifactError):
    """A bundle that cannot be written or read as asked; the message names the file or artifact."""


@dataclass(frozen=True)
class Entry:
    stage: str
    id: str
    payload_digest: str
    files: int
    bytes: int


def closure(store: Store, refs: Iterable[str]) -> list[Artifact]:
    """The artifacts `refs` name (ids, prefixes or stage/prefix) and all their inputs, inputs first."""
    order: list[Artifact] = []
    seen: set[str] = set()

    def visit(art: Artifact) -> None:
        if art.id in seen:
            return
        for role, input_id in sorted(art.inputs.items()):
            try:
                dep = store.find(input_id, verify=False)
            except ArtifactError:
                raise BundleError(
                    f"{art.stage}/{art.id}: its input {role} = {input_id} is not in {store.root}, so the bundle "
                    "would not be complete"
                ) from None
            visit(dep)
        seen.add(art.id)
        order.append(art)

    for ref in refs:
        visit(store.find(ref, verify=False))
    return order


def _entry(art: Artifact) -> Entry:
    files = art.manifest["files"]
    return Entry(art.stage, art.id, art.manifest["payload_digest"], len(files), sum(f["bytes"] for f in files.values()))


def _members(art: Artifact) -> list[str]:
    return [MANIFEST, MANIFEST_DIGEST, *sorted(art.manifest["files"])]


def _info(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size, info.mode, info.mtime = size, 0o644, 0
    return info


def write_bundle(store: Store, refs: Iterable[str], out: Path) -> list[Entry]:
    """Write the bundle of `refs` and their inputs to `out` (which must not exist); returns what it holds."""
    refs = list(refs)
    if not refs:
        raise BundleError("bundle: name at least one artifact (id, prefix or stage/prefix)")
    if out.exists():
        raise BundleError(f"{out}: exists; a bundle is never written over a file (give a new name)")
    arts = [store.verify(a.stage, a.id, deep=True) for a in closure(store, refs)]
    for art in arts:
        if not store.sealed(art):
            raise BundleError(f"{art.stage}/{art.id}: its manifest has no {MANIFEST_DIGEST} (`vipra artifacts adopt`)")
    entries = [_entry(a) for a in arts]
    index = json.dumps({"format": FORMAT, "artifacts": [e.__dict__ for e in entries]}, indent=1).encode() + b"\n"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        with tarfile.open(tmp, "w", format=tarfile.PAX_FORMAT) as tar:
            tar.addfile(_info(INDEX, len(index)), io.BytesIO(index))
            for art in arts:
                for rel in _members(art):
                    path = art.path / rel
                    with path.open("rb") as f:
                        tar.addfile(_info(f"{art.stage}/{art.id}/{rel}", path.stat().st_size), f)
        os.replace(tmp, out)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise BundleError(disk_error_message(e, f"writing the bundle {out}")) from None
    return entries


def _read_index(tar: tarfile.TarFile, name: Path) -> list[Entry]:
    first = tar.next()
    if first is None or first.name != INDEX or not first.isfile():
        raise BundleError(f"{name}: not a bundle (its first member is not {INDEX})")
    try:
        index = json.loads(tar.extractfile(first).read())
        if index.get("format") != FORMAT:
            raise BundleError(f"{name}: {INDEX} format {index.get('format')!r}, expected {FORMAT!r}")
        return [Entry(**e) for e in index["artifacts"]]
    except (ValueError, KeyError, TypeError) as e:
        raise BundleError(f"{name}: {INDEX} is not a bundle index ({e})") from None


def list_bundle(path: Path) -> list[Entry]:
    try:
        with tarfile.open(path, "r:") as tar:
            return _read_index(tar, path)
    except (OSError, tarfile.TarError) as e:
        raise BundleError(f"{path}: cannot be read as a bundle ({e})") from None


def read_bundle(path: Path, store: Store) -> list[tuple[Entry, str]]:
    """Add the bundle's artifacts to `store`; returns each with 'added' or 'kept' (already there, identical)."""
    store.ensure_marked()
    staging_root = store.root / ".tmp"
    staging_root.mkdir(exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix="bundle-", dir=staging_root))
    try:
        try:
            with tarfile.open(path, "r:") as tar:
                entries = _read_index(tar, path)
                wanted = {f"{e.stage}/{e.id}" for e in entries}
                for m in tar.getmembers()[1:]:  # after the index
                    member = _MEMBER.fullmatch(m.name)
                    if not member or member.group(1) not in wanted or not m.isfile() or not _plain(member.group(2)):
                        raise BundleError(
                            f"{path}: member {m.name!r} is not a regular file inside one of the artifacts "
                            f"{INDEX} lists (expected <stage>/<16 hex id>/<relative path>)"
                        )
                    dest = staging / m.name
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    with tar.extractfile(m) as src, dest.open("wb") as f:
                        shutil.copyfileobj(src, f)
        except (OSError, tarfile.TarError) as e:
            raise BundleError(f"{path}: cannot be read as a bundle ({e})") from None
        staged = Store(staging)
        results = []
        # every artifact verified (and checked against the store) before the first one is added
        for e in entries:
            where = f"{path}: {e.stage}/{e.id}"
            if not (staging / e.stage / e.id / MANIFEST).is_file():
                raise BundleError(f"{where}: listed in {INDEX} but not in the bundle")
            try:
                art = staged.verify(e.stage, e.id, deep=True)
            except ArtifactError as err:
                raise BundleError(f"{where}: does not verify ({err})") from None
            if art.manifest.get("payload_digest") != e.payload_digest:
                raise BundleError(f"{where}: payload digest differs from {INDEX}'s")
            if store.exists(e.stage, e.id):
                held = store.path_of(e.stage, e.id) / MANIFEST
                if held.read_bytes() != (art.path / MANIFEST).read_bytes():
                    raise BundleError(
                        f"{where}: {store.root} already has {e.stage}/{e.id} with another manifest; nothing replaced"
                    )
                results.append((e, "kept"))
            else:
                results.append((e, "added"))
        for e, how in results:
            if how == "added":
                target = store.path_of(e.stage, e.id)
                try:
                    target.parent.mkdir(exist_ok=True)
                    os.rename(staging / e.stage / e.id, target)
                except OSError as err:  # e.g. a folder of that name without a manifest (a build in progress)
                    raise BundleError(f"{path}: {e.stage}/{e.id}: cannot be added as {target} ({err})") from None
                store.verify(e.stage, e.id, deep=True)
        return results
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _plain(rel: str) -> bool:
    """A relative path with no empty, '.' or '..' part (nothing escapes the artifact's folder)."""
    parts = rel.split("/")
    return bool(rel) and not rel.startswith("/") and all(p not in ("", ".", "..") for p in parts)
