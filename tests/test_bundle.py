"""`vipra_jax.bundle`: artifacts and their inputs carried to another store as one file, verified, never replacing."""

import hashlib
import io
import json
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from vipra_jax.artifacts import ArtifactError, Store
from vipra_jax.bundle import BundleError, closure, list_bundle, read_bundle, write_bundle
from vipra_jax.code_version import CodeVersion

ROOT = Path(__file__).resolve().parents[1]
CODE = CodeVersion("tests.toy", {"tests.toy": "3" * 64})


def _build(store, stage, inputs=None, payload=b"", seed=0, sub=False):
    def produce(d: Path):
        (d / "data.bin").write_bytes(payload)
        if sub:
            (d / "snapshots" / "step_1").mkdir(parents=True)
            (d / "snapshots" / "step_1" / "params.npz").write_bytes(payload[::-1])
        return {"n": len(payload)}

    art, _ = store.build(stage, 1, {"stage": stage}, inputs or {}, seed, produce, code=CODE)
    return art


@pytest.fixture
def chain(tmp_path):
    """videos -> latent -> pretrain, tokenizer -> pretrain, and an unrelated artifact that stays behind."""
    store = Store(tmp_path / "a")
    videos = _build(store, "videos", payload=b"v" * 3000)
    latent = _build(store, "latent", {"videos": videos}, payload=bytes(range(256)) * 5)
    tok = _build(store, "tokenizer", {"videos": videos}, payload=b"t" * 100)
    pre = _build(store, "pretrain", {"labels": latent, "tokenizer": tok}, payload=b"p" * 5000, sub=True)
    other = _build(store, "videos", payload=b"other", seed=1)
    return store, videos, latent, tok, pre, other


def test_a_bundle_carries_the_artifacts_and_their_inputs_and_a_fresh_store_reuses_them(chain, tmp_path):
    store, videos, latent, tok, pre, other = chain
    assert [a.id for a in closure(store, [pre.id[:6]])] == [videos.id, latent.id, tok.id, pre.id]  # inputs first
    out = tmp_path / "up.tar"
    entries = write_bundle(store, [f"pretrain/{pre.id[:8]}"], out)
    assert [(e.stage, e.id) for e in entries] == [(a.stage, a.id) for a in (videos, latent, tok, pre)]
    assert entries[-1].files == 2 and entries[-1].bytes == 10000 and entries[-1].payload_digest
    assert list_bundle(out) == entries
    # the same artifacts give the same bytes (fixed order and metadata)
    again = tmp_path / "again.tar"
    write_bundle(store, [pre.id], again)
    assert hashlib.sha256(out.read_bytes()).digest() == hashlib.sha256(again.read_bytes()).digest()

    fresh = Store(tmp_path / "b")
    got = read_bundle(out, fresh)
    assert [(e.id, how) for e, how in got] == [(a.id, "added") for a in (videos, latent, tok, pre)]
    assert not fresh.exists("videos", other.id)  # not an input of what was asked for
    for a in (videos, latent, tok, pre):
        b = fresh.verify(a.stage, a.id, deep=True)
        assert b.manifest == a.manifest
        for rel in a.files:
            assert b.file(rel).read_bytes() == a.file(rel).read_bytes()
    assert not any((fresh.root / ".tmp").iterdir())  # the staging folder is gone
    # a build of the same recipe and code is a cache hit: the bundle's artifact, not a rebuild
    art, built = fresh.build(
        "pretrain",
        1,
        {"stage": "pretrain"},
        {"labels": latent, "tokenizer": tok},
        0,
        lambda d: pytest.fail("rebuilt"),
        code=CODE,
    )
    assert not built and art.id == pre.id
    # reading it again keeps what is there
    assert [how for _, how in read_bundle(out, fresh)] == ["kept"] * 4


def test_the_cli_bundles_and_unbundles_with_one_line_per_artifact(chain, tmp_path):
    store, videos, latent, tok, pre, _ = chain
    out = tmp_path / "lat.tar"

    def vipra(*args):
        return subprocess.run([sys.executable, "-m", "stages.cli", *args], cwd=ROOT, capture_output=True, text=True)

    r = vipra("artifacts", "--store", str(store.root), "bundle", f"latent/{latent.id[:6]}", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert f"videos/{videos.id}: 1 files" in r.stdout and f"wrote {out}: 2 artifacts" in r.stdout
    r = vipra("artifacts", "--store", str(tmp_path / "c"), "unbundle", str(out))
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [
        f"added videos/{videos.id}",
        f"added latent/{latent.id}",
        f"{tmp_path / 'c'}: 2 added, 0 already there (identical)",
    ]
    r = vipra("artifacts", "--store", str(store.root), "bundle", latent.id, "--out", str(out))
    assert (
        r.returncode == 2
        and r.stderr.strip() == f"error: {out}: exists; a bundle is never written over a file (give a new name)"
    )


def test_a_bundle_missing_an_input_is_refused_before_writing(chain, tmp_path):
    store, videos, latent, *_ = chain
    (store.path_of("videos", videos.id) / "manifest.json").rename(tmp_path / "away.json")
    with pytest.raises(BundleError, match=rf"latent/{latent.id}: its input videos = {videos.id} is not in"):
        write_bundle(store, [latent.id], tmp_path / "x.tar")
    assert not (tmp_path / "x.tar").exists()


def test_a_damaged_payload_is_refused_when_bundling(chain, tmp_path):
    store, _, latent, *_ = chain
    (latent.path / "data.bin").write_bytes(b"x" * 1280)  # same size, other bytes
    with pytest.raises(ArtifactError, match="data.bin: sha256"):
        write_bundle(store, [latent.id], tmp_path / "x.tar")
    assert not list(tmp_path.glob("*.tar")) and not list(tmp_path.glob(".x.tar.tmp"))


def _rewrite(src: Path, dst: Path, edit):
    """Copy a bundle member by member through `edit(name, data) -> (name, data) | None`."""
    with tarfile.open(src) as a, tarfile.open(dst, "w", format=tarfile.PAX_FORMAT) as b:
        for m in a:
            got = edit(m.name, a.extractfile(m).read())
            if got is not None:
                name, data = got
                info = tarfile.TarInfo(name)
                info.size = len(data)
                b.addfile(info, io.BytesIO(data))


def test_a_corrupt_or_foreign_bundle_adds_nothing(chain, tmp_path):
    store, videos, latent, tok, pre, _ = chain
    out = tmp_path / "up.tar"
    write_bundle(store, [pre.id], out)
    cases = {
        # a flipped payload byte: the manifest's sha256 catches it
        "flip": (lambda n, d: (n, d[:-1] + b"!") if n == f"latent/{latent.id}/data.bin" else (n, d), "sha256"),
        # a manifest edited without its digest
        "manifest": (
            lambda n, d: (
                (n, d.replace(b'"n": 1280', b'"n": 1281')) if n == f"latent/{latent.id}/manifest.json" else (n, d)
            ),
            "does not verify",
        ),
        # a path that climbs out of the artifact's folder
        "escape": (
            lambda n, d: ("videos/../../evil" if n.endswith("videos/" + videos.id + "/data.bin") else n, d),
            "is not a regular file inside one of the artifacts",
        ),
        # a folder that only starts like a listed artifact's
        "sibling": (
            lambda n, d: (f"videos/{videos.id}0/data.bin" if n == f"videos/{videos.id}/data.bin" else n, d),
            "is not a regular file inside one of the artifacts",
        ),
        # an artifact listed in the index whose files were left out
        "dropped": (lambda n, d: None if n.startswith(f"tokenizer/{tok.id}/") else (n, d), "listed in bundle.json"),
        "not a bundle": (lambda n, d: None if n == "bundle.json" else (n, d), "not a bundle"),
    }
    for name, (edit, message) in cases.items():
        bad = tmp_path / f"{name}.tar"
        _rewrite(out, bad, edit)
        fresh = Store(tmp_path / f"store-{name.replace(' ', '_')}")
        with pytest.raises(BundleError, match=message):
            read_bundle(bad, fresh)
        assert not [p for p in fresh.root.iterdir() if not p.name.startswith(".")], name  # nothing added
        assert not any((fresh.root / ".tmp").iterdir()), name
    (tmp_path / "junk.tar").write_bytes(b"not a tar at all" * 10)
    with pytest.raises(BundleError, match="junk.tar: cannot be read as a bundle"):
        read_bundle(tmp_path / "junk.tar", Store(tmp_path / "j"))


def test_a_store_holding_another_artifact_of_that_id_keeps_it(chain, tmp_path):
    store, videos, *_ = chain
    out = tmp_path / "v.tar"
    write_bundle(store, [videos.id], out)
    fresh = Store(tmp_path / "b")
    read_bundle(out, fresh)
    held = fresh.path_of("videos", videos.id) / "manifest.json"
    m = json.loads(held.read_text())
    m["host"] = {"node": "elsewhere"}
    held.write_text(json.dumps(m))
    before = held.read_bytes()
    with pytest.raises(BundleError, match=rf"already has videos/{videos.id} with another manifest; nothing replaced"):
        read_bundle(out, fresh)
    assert held.read_bytes() == before


def test_a_folder_of_that_id_without_a_manifest_is_left_alone(chain, tmp_path):
    store, videos, latent, *_ = chain
    out = tmp_path / "lat.tar"
    write_bundle(store, [latent.id], out)
    fresh = Store(tmp_path / "b")
    fresh.ensure_marked()
    busy = fresh.path_of("latent", latent.id)
    busy.mkdir(parents=True)
    (busy / "half-written.bin").write_bytes(b"x")  # e.g. what a crashed copy left
    with pytest.raises(BundleError, match=rf"latent/{latent.id}: cannot be added as {busy}"):
        read_bundle(out, fresh)
    assert sorted(p.name for p in busy.iterdir()) == ["half-written.bin"]
