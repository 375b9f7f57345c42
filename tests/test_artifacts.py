import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stages import cli
from vipra_jax.artifacts import (
    ArtifactCorrupted,
    ArtifactError,
    LegacyArtifact,
    Store,
    artifact_id,
    canonical_json,
)
from vipra_jax.code_version import CodeVersion

WORKER = Path(__file__).with_name("store_worker.py")
# The code a test's `produce` stands for; the runner's tests use real stage modules' versions.
CODE = CodeVersion("tests.toy", {"tests.toy": "1" * 64})
OTHER_CODE = CodeVersion("tests.toy", {"tests.toy": "2" * 64})
V = CODE.version

leaf = st.one_of(
    st.integers(-(10**6), 10**6), st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=8), st.booleans()
)
configs = st.dictionaries(
    st.text(min_size=1, max_size=6),
    st.one_of(leaf, st.dictionaries(st.text(min_size=1, max_size=6), leaf, max_size=4)),
    max_size=6,
)
ids = st.dictionaries(
    st.sampled_from(["videos", "demos", "vq", "lam"]), st.text("0123456789abcdef", min_size=16, max_size=16), max_size=3
)


@settings(max_examples=200, deadline=None)
@given(cfg=configs, inputs=ids, seed=st.integers(0, 2**31))
def test_id_is_deterministic_and_ignores_key_order(cfg, inputs, seed):
    a = artifact_id("latent", 1, cfg, inputs, seed, code_version=V)
    reordered = json.loads(json.dumps(dict(reversed(list(cfg.items())))))
    b = artifact_id("latent", 1, reordered, dict(reversed(list(inputs.items()))), seed, code_version=V)
    assert a == b and len(a) == 16 and int(a, 16) >= 0
    recipe = {"stage": "latent", "schema_version": 1, "code_version": V, "config": cfg, "inputs": inputs, "seed": seed}
    assert a == hashlib.sha256(canonical_json(recipe).encode()).hexdigest()[:16]


@settings(max_examples=200, deadline=None)
@given(cfg=configs, inputs=ids, seed=st.integers(0, 2**31), data=st.data())
def test_id_changes_with_every_part_of_the_recipe(cfg, inputs, seed, data):
    base = artifact_id("latent", 1, cfg, inputs, seed, code_version=V)
    assert artifact_id("pretrain", 1, cfg, inputs, seed, code_version=V) != base
    assert artifact_id("latent", 2, cfg, inputs, seed, code_version=V) != base
    assert artifact_id("latent", 1, cfg, inputs, seed + 1, code_version=V) != base
    assert artifact_id("latent", 1, {**cfg, "extra_key": 0}, inputs, seed, code_version=V) != base
    assert artifact_id("latent", 1, cfg, inputs, seed, code_version=OTHER_CODE.version) != base
    if cfg:
        key = data.draw(st.sampled_from(sorted(cfg)))
        new = data.draw(leaf.filter(lambda v: canonical_json(v) != canonical_json(cfg[key])))
        assert artifact_id("latent", 1, {**cfg, key: new}, inputs, seed, code_version=V) != base
    if inputs:
        role = data.draw(st.sampled_from(sorted(inputs)))
        other = "f" * 16 if inputs[role] != "f" * 16 else "0" * 16
        assert artifact_id("latent", 1, cfg, {**inputs, role: other}, seed, code_version=V) != base


def test_id_refuses_non_int_seed_nan_and_a_bad_code_version():
    with pytest.raises(ArtifactError, match="seed: expected an int"):
        artifact_id("x", 1, {}, {}, 1.5, code_version=V)
    with pytest.raises(ValueError):
        artifact_id("x", 1, {"lr": float("nan")}, {}, 0, code_version=V)
    with pytest.raises(ArtifactError, match="code_version: expected 16 hex digits, got 'main'"):
        artifact_id("x", 1, {}, {}, 0, code_version="main")


def _produce(build_dir: Path, content: bytes = b"hello") -> dict:
    (build_dir / "weights.bin").write_bytes(content)
    (build_dir / "nested").mkdir()
    (build_dir / "nested" / "stats.json").write_text('{"mean": 0}')
    return {"loss": 0.5}


def test_build_writes_manifest_with_hashes_and_recipe(tmp_path):
    store = Store(tmp_path)
    src, _ = store.build("collect", 1, {"n": 2}, {}, 0, _produce, code=CODE)
    art, built = store.build("latent", 3, {"lr": 0.1}, {"videos": src}, 7, _produce, code=CODE)
    assert built
    m = json.loads((art.path / "manifest.json").read_text())
    assert m["stage"] == "latent" and m["schema_version"] == 3 and m["seed"] == 7
    assert m["config"] == {"lr": 0.1} and m["inputs"] == {"videos": src.id}
    assert m["code_version"] == V and m["code"] == {"version": V, "module": "tests.toy", "modules": CODE.modules}
    assert m["id"] == artifact_id("latent", 3, {"lr": 0.1}, {"videos": src.id}, 7, code_version=V) == art.path.name
    assert art.code == CODE
    assert m["files"] == {
        "weights.bin": {"sha256": hashlib.sha256(b"hello").hexdigest(), "bytes": 5},
        "nested/stats.json": {"sha256": hashlib.sha256(b'{"mean": 0}').hexdigest(), "bytes": 11},
    }
    assert m["metrics"]["loss"] == 0.5 and m["metrics"]["build_seconds"] >= 0
    assert m["package_version"] == "0.1.0" and "hostname" in m["host"] and m["created"].endswith("+00:00")
    assert art.path == tmp_path / "latent" / m["id"]
    assert list((tmp_path / ".tmp").iterdir()) == []


def test_cache_hit_skips_the_build_and_force_rebuilds(tmp_path):
    store, calls = Store(tmp_path), []

    def produce(d):
        calls.append(d)
        return _produce(d, content=f"build {len(calls)}".encode())

    a1, built1 = store.build("latent", 1, {"lr": 0.1}, {}, 0, produce, code=CODE)
    a2, built2 = store.build("latent", 1, {"lr": 0.1}, {}, 0, produce, code=CODE)
    assert (built1, built2, len(calls)) == (True, False, 1)
    assert a1.path == a2.path and a2.manifest == a1.manifest
    a3, built3 = store.build("latent", 1, {"lr": 0.1}, {}, 0, produce, code=CODE, force=True)
    assert built3 and len(calls) == 2 and a3.path == a1.path
    assert (a3.path / "weights.bin").read_bytes() == b"build 2"
    assert store.load("latent", a3.id).manifest["files"]["weights.bin"]["bytes"] == 7
    assert sorted(p.name for p in (tmp_path / ".tmp").iterdir()) == []
    _, built4 = store.build("latent", 1, {"lr": 0.2}, {}, 0, produce, code=CODE)
    assert built4 and len(store.list("latent")) == 2


def test_failed_build_leaves_nothing_behind(tmp_path):
    store = Store(tmp_path)

    def broken(d):
        (d / "half.bin").write_bytes(b"x")
        raise RuntimeError("training diverged")

    with pytest.raises(RuntimeError, match="training diverged"):
        store.build("latent", 1, {}, {}, 0, broken, code=CODE)
    assert store.list() == [] and list((tmp_path / ".tmp").iterdir()) == []
    art, built = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)  # the lock was released
    assert built and store.load("latent", art.id).id == art.id


@pytest.mark.parametrize("deep", [False, True])
def test_flipping_one_byte_is_detected_and_names_the_file(tmp_path, deep):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, lambda d: _produce(d, content=bytes(1000)), code=CODE)
    store.load("latent", art.id)  # warms the size+mtime record
    target = art.path / "weights.bin"
    data = bytearray(target.read_bytes())
    data[500] ^= 0x01
    target.write_bytes(bytes(data))
    with pytest.raises(ArtifactCorrupted, match=r"weights\.bin: sha256 .* does not match"):
        store.verify("latent", art.id, deep=deep)


def test_a_flip_that_kept_its_mtime_is_caught_by_every_load(tmp_path):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, lambda d: _produce(d, content=bytes(1000)), code=CODE)
    store.load("latent", art.id)  # warms the record
    target = art.path / "weights.bin"
    st = target.stat()
    time.sleep(0.05)  # past the file system's coarse clock tick
    target.write_bytes(b"\x01" + bytes(999))
    os.utime(target, ns=(st.st_atime_ns, st.st_mtime_ns))  # size and mtime as recorded
    assert (target.stat().st_size, target.stat().st_mtime_ns) == (st.st_size, st.st_mtime_ns)
    with pytest.raises(ArtifactCorrupted, match=r"weights\.bin: sha256 .* does not match"):  # the ctime moved
        store.load("latent", art.id)
    with pytest.raises(ArtifactCorrupted, match="weights.bin"):
        store.verify("latent", art.id, deep=True)


def test_missing_extra_and_edited_manifest_are_refused(tmp_path):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    (art.path / "stray.txt").write_text("?")
    with pytest.raises(ArtifactCorrupted, match=r"stray\.txt: file not in manifest\.json"):
        store.load("latent", art.id)
    (art.path / "stray.txt").unlink()
    (art.path / "nested" / "stats.json").unlink()
    with pytest.raises(ArtifactCorrupted, match=r"nested/stats\.json: payload file is missing"):
        store.load("latent", art.id)
    m = json.loads((art.path / "manifest.json").read_text())
    m["seed"] = 1
    (art.path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ArtifactCorrupted, match="recipe hashes to"):
        store.load("latent", art.id)
    m["seed"] = 0
    m["code"]["modules"]["tests.toy"] = "3" * 64  # a code record that does not hash to the manifest's version
    (art.path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ArtifactCorrupted, match="field 'code' or 'code_version': code record: its modules hash"):
        store.load("latent", art.id)
    with pytest.raises(ArtifactError, match="latent/0000000000000000: no such artifact"):
        store.load("latent", "0" * 16)


def test_other_code_builds_its_own_artifact(tmp_path):
    store = Store(tmp_path)
    a, built_a = store.build("latent", 1, {"lr": 0.1}, {}, 0, _produce, code=CODE)
    b, built_b = store.build("latent", 1, {"lr": 0.1}, {}, 0, _produce, code=OTHER_CODE)
    assert built_a and built_b and a.id != b.id
    assert (a.code, b.code) == (CODE, OTHER_CODE)
    assert store.build("latent", 1, {"lr": 0.1}, {}, 0, _produce, code=CODE) == (a, False)


def _make_legacy(store: Store, stage: str = "collect") -> Path:
    """An artifact exactly as the store wrote it before code versions: no code fields, the old recipe's id."""
    art, _ = store.build(stage, 1, {"n": 1}, {}, 0, _produce, code=CODE)
    m = json.loads((art.path / "manifest.json").read_text())
    del m["code_version"], m["code"]
    recipe = {k: m[k] for k in ("stage", "schema_version", "config", "inputs", "seed")}
    m["id"] = hashlib.sha256(canonical_json(recipe).encode()).hexdigest()[:16]
    (art.path / "manifest.json").write_text(json.dumps(m))
    old = art.path.parent / m["id"]
    art.path.rename(old)
    return old


def test_an_old_store_is_reported_and_never_reused(tmp_path, capsys):
    store = Store(tmp_path)
    old = _make_legacy(store)
    assert store.list() == [] and store.legacy() == [old] and store.legacy("collect") == [old]
    with pytest.raises(ArtifactError, match=r"collect: no artifact in .*1 older one\(s\) there were built before code"):
        store.latest("collect")
    with pytest.raises(LegacyArtifact, match=r"built before code versions entered artifact ids .*make collect"):
        store.find(f"collect/{old.name[:6]}")
    with pytest.raises(LegacyArtifact, match="no 'code_version' in its manifest.json"):
        store.load("collect", old.name)
    new, built = store.build("collect", 1, {"n": 1}, {}, 0, _produce, code=CODE)
    assert built and new.id != old.name and store.list() == [new]

    base = ["artifacts", "--store", str(tmp_path)]
    assert cli.main([*base, "ls"]) == 0
    out = capsys.readouterr().out
    assert f"LEGACY collect    {old.name}" in out and "1 legacy artifact(s), built before code versions" in out
    assert cli.main([*base, "verify"]) == 1
    out = capsys.readouterr().out
    assert f"LEGACY   collect/{old.name}" in out and "1 ok, 0 corrupt, 1 legacy" in out
    assert cli.main([*base, "show", old.name[:6]]) == 2
    assert "never reused" in capsys.readouterr().err
    assert store.gc().removed == [] and old.exists()  # only on request
    assert cli.main([*base, "gc", "--legacy"]) == 0
    assert f"removed {old}" in capsys.readouterr().out and not old.exists() and new.path.exists()
    assert cli.main([*base, "verify"]) == 0


def test_gc_removes_finished_builds_work_and_unfinished_ones_only_when_asked(tmp_path, capsys):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    done = store.work_path("latent", art.id)
    killed = store.work_path("latent", "f" * 16)
    for d in (done, killed):
        d.mkdir(parents=True)
        (d / "ckpt").write_bytes(b"x")
    assert store.unfinished() == [killed]
    assert cli.main(["artifacts", "--store", str(tmp_path), "ls"]) == 0
    assert "1 unfinished build(s)" in capsys.readouterr().out
    assert store.gc().removed == [done] and killed.exists()
    with store._lock("latent", "f" * 16):  # a live builder holds it
        assert store.gc(work=True).removed == []
    assert store.gc(work=True).removed == [killed] and not killed.exists() and art.path.exists()


def _start_worker(tmp_path: Path, calls: Path, delay: float) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(WORKER), str(tmp_path / "store"), str(calls), str(delay)],
        stdout=subprocess.PIPE,
        text=True,
    )


def test_two_processes_building_one_id_end_with_one_good_artifact(tmp_path):
    calls = tmp_path / "calls.log"
    procs = [_start_worker(tmp_path, calls, 1.0) for _ in range(2)]
    outs = [p.communicate(timeout=120)[0].split("\n") for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    results = sorted(line.split() for out in outs for line in out if line and not line.startswith("producing"))
    assert len(calls.read_text().split()) == 1  # only one process ran the build
    (path_a, built_a), (path_b, built_b) = results
    assert path_a == path_b and sorted([built_a, built_b]) == ["False", "True"]
    store = Store(tmp_path / "store")
    (only,) = store.list()
    assert store.verify("toy", only.id, deep=True).files == ["payload.bin", "sub/second.txt"]
    assert list((tmp_path / "store" / ".tmp").iterdir()) == []


def test_a_builder_killed_midway_leaves_no_artifact_and_gc_cleans_up(tmp_path):
    calls = tmp_path / "calls.log"
    proc = _start_worker(tmp_path, calls, 60.0)
    assert proc.stdout.readline().strip() == "producing"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    store = Store(tmp_path / "store")
    assert store.list() == []
    (orphan,) = (tmp_path / "store" / ".tmp").iterdir()
    assert store.gc(dry_run=True).removed == [orphan] and orphan.exists()
    assert store.gc().removed == [orphan] and not orphan.exists()
    t0 = time.monotonic()
    proc = _start_worker(tmp_path, calls, 0.0)  # the dead process's lock does not block a new build
    out = proc.communicate(timeout=120)[0]
    assert proc.returncode == 0 and out.strip().endswith("True") and time.monotonic() - t0 < 60
    assert len(store.list()) == 1


def test_gc_keep_prunes_old_unreferenced_artifacts_but_keeps_inputs(tmp_path):
    store = Store(tmp_path)
    old_src, _ = store.build("collect", 1, {"n": 1}, {}, 0, _produce, code=CODE)
    new_src, _ = store.build("collect", 1, {"n": 2}, {}, 0, _produce, code=CODE)
    user, _ = store.build("latent", 1, {}, {"videos": old_src}, 0, _produce, code=CODE)
    removed = store.gc(keep=1).removed
    assert new_src.path not in removed and user.path not in removed and old_src.path not in removed
    orphan, _ = store.build("latent", 1, {"lr": 2}, {"videos": new_src}, 0, _produce, code=CODE)
    removed = store.gc(keep=1).removed  # the orphan is the newest latent now, so `user` and then old_src go
    assert user.path in removed and old_src.path in removed
    assert {a.id for a in store.list()} == {new_src.id, orphan.id}


def test_cli_ls_show_verify_gc(tmp_path, capsys):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {"lr": 0.1}, {}, 5, _produce, code=CODE)
    base = ["artifacts", "--store", str(tmp_path)]
    assert cli.main([*base, "ls"]) == 0
    out = capsys.readouterr().out
    assert f"latent            {art.id} {V[:8]}?" in out and "? the module that built it is not in" in out
    assert cli.main([*base, "show", art.id[:6]]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["seed"] == 5 and shown["code_version"] == V
    assert cli.main([*base, "verify"]) == 0
    assert (
        f"ok       latent/{art.id} (2 files, code {V}, its module is not in this checkout)" in capsys.readouterr().out
    )
    (art.path / "weights.bin").write_bytes(b"HELLO")
    assert cli.main([*base, "verify", f"latent/{art.id}"]) == 1
    assert "CORRUPT  latent/" in capsys.readouterr().out
    assert cli.main([*base, "show", "ffff"]) == 2
    assert "no artifact id starts with" in capsys.readouterr().err
    assert cli.main([*base, "gc", "--dry-run"]) == 0
    assert "would remove 0 paths" in capsys.readouterr().out


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("keep", ["-1", "0", "two"])
def test_gc_refuses_an_impossible_keep_and_leaves_the_store_byte_for_byte(tmp_path, capsys, keep):
    store = Store(tmp_path)
    store.build("collect", 1, {"n": 1}, {}, 0, _produce, code=CODE)
    store.build("latent", 1, {"n": 2}, {}, 0, _produce, code=CODE)
    before = _tree_bytes(tmp_path)
    with pytest.raises(SystemExit) as e:
        cli.main(["artifacts", "--store", str(tmp_path), "gc", "--keep", keep])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "argument --keep: expected a count of artifacts per stage (>= 1)" in err
    assert _tree_bytes(tmp_path) == before
    with pytest.raises(ArtifactError, match=r"gc: keep -1; expected a count of artifacts per stage \(>= 1\)"):
        store.gc(keep=-1)
    assert _tree_bytes(tmp_path) == before


def test_a_waiter_is_told_who_builds_and_gives_up_after_its_timeout(tmp_path, capsys):
    import threading

    started, release = threading.Event(), threading.Event()

    def slow(build_dir):
        started.set()
        release.wait(30)
        return _produce(build_dir)

    builder = threading.Thread(target=lambda: Store(tmp_path).build("latent", 1, {}, {}, 0, slow, code=CODE))
    builder.start()
    assert started.wait(30)
    impatient = Store(tmp_path, lock_timeout=0.5)
    with pytest.raises(ArtifactError, match=rf"^latent/\w+: still being built by pid {os.getpid()} on .* since "):
        impatient.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    assert f"being built by pid {os.getpid()} on" in capsys.readouterr().err
    release.set()
    builder.join(30)
    art, built = impatient.build("latent", 1, {}, {}, 0, _produce, code=CODE)  # now a hit, no wait
    assert not built and art.file("weights.bin").read_bytes() == b"hello"


def test_a_read_only_store_serves_cache_hits_ls_show_and_verify(tmp_path, monkeypatch, capsys):
    import builtins

    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {"lr": 0.1}, {}, 0, _produce, code=CODE)
    shutil.rmtree(tmp_path / ".verified", ignore_errors=True)
    before = _tree_bytes(tmp_path)
    real_open, real_mkdir = builtins.open, Path.mkdir

    def refuse_writes(file, mode="r", *a, **k):  # the tests run as root, where chmod does not stop a write
        if any(c in mode for c in "wax+") and str(tmp_path) in str(file):
            raise PermissionError(30, "Read-only file system", str(file))
        return real_open(file, mode, *a, **k)

    def refuse_mkdir(self, *a, **k):
        if str(tmp_path) in str(self):
            raise PermissionError(30, "Read-only file system", str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(builtins, "open", refuse_writes)
    monkeypatch.setattr(Path, "mkdir", refuse_mkdir)
    hit, built = Store(tmp_path).build("latent", 1, {"lr": 0.1}, {}, 0, _produce, code=CODE)
    assert not built and hit.id == art.id
    base = ["artifacts", "--store", str(tmp_path)]
    assert cli.main([*base, "ls"]) == 0 and art.id in capsys.readouterr().out
    assert cli.main([*base, "show", art.id]) == 0 and json.loads(capsys.readouterr().out)["id"] == art.id
    assert cli.main([*base, "verify"]) == 0 and "1 ok, 0 corrupt" in capsys.readouterr().out
    monkeypatch.undo()
    assert _tree_bytes(tmp_path) == before


def test_a_store_root_that_is_a_file_is_one_line(tmp_path):
    (tmp_path / "store").write_text("not a store")
    with pytest.raises(ArtifactError, match=r"store: the store root is a file, expected a directory"):
        Store(tmp_path / "store")


def test_verify_reports_every_unreadable_artifact_and_gc_removes_only_manifestless_debris(tmp_path, capsys):
    store = Store(tmp_path)
    good, _ = store.build("collect", 1, {"n": 1}, {}, 0, _produce, code=CODE)
    gone, _ = store.build("latent", 1, {"n": 2}, {}, 0, _produce, code=CODE)
    edited, _ = store.build("latent", 1, {"n": 3}, {}, 0, _produce, code=CODE)
    digest, _ = store.build("latent", 1, {"n": 4}, {}, 0, _produce, code=CODE)
    (gone.path / "manifest.json").unlink()  # a manifest deleted
    m = json.loads((edited.path / "manifest.json").read_text())
    m["config"] = {"n": 99}  # an edited config
    (edited.path / "manifest.json").write_text(json.dumps(m))
    m = json.loads((digest.path / "manifest.json").read_text())
    m["payload_digest"] = "0" * 64  # an edited payload digest
    (digest.path / "manifest.json").write_text(json.dumps(m))
    (tmp_path / "latent" / "notes").mkdir()  # not named like an artifact: not the store's business
    base = ["artifacts", "--store", str(tmp_path)]
    assert cli.main([*base, "verify"]) == 1
    out = capsys.readouterr().out
    assert f"ok       collect/{good.id}" in out
    assert f"CORRUPT  latent/{gone.id}: " in out and "no manifest.json" in out
    assert f"CORRUPT  latent/{edited.id}: " in out and "recipe hashes to" in out
    assert f"CORRUPT  latent/{digest.id}: " in out and "payload_digest 0000000000000000… is not the digest" in out
    assert out.strip().splitlines()[-1] == "1 ok, 3 corrupt"
    assert cli.main([*base, "ls"]) == 0
    assert "3 directories named like artifacts cannot be read" in capsys.readouterr().out
    with pytest.raises(ArtifactCorrupted, match="payload_digest"):
        store.load("latent", digest.id)
    assert cli.main([*base, "gc", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert f"would move {gone.path} -> {tmp_path / '.quarantine'}" in out and gone.path.exists()
    assert "would remove 1 paths, would move 1 to quarantine" in out  # the removed one: its .verified record
    payload = _tree_bytes(gone.path)
    assert cli.main([*base, "gc"]) == 0
    (moved,) = (tmp_path / ".quarantine").iterdir()  # a payload without a manifest is kept, out of the way
    assert not gone.path.exists() and _tree_bytes(moved) == payload and moved.name.startswith(f"latent-{gone.id}-")
    assert edited.path.exists() and digest.path.exists()  # damaged ones stay for a look
    assert (tmp_path / "latent" / "notes").is_dir() and good.path.exists()


def test_manifest_names_the_commit_the_runner_passes(tmp_path, monkeypatch):
    """A copy with a stale .git (the GPU runner's tree) records the sending checkout's commit from VIPRA_GIT_COMMIT."""
    monkeypatch.setenv("VIPRA_GIT_COMMIT", "0123abcd" * 5)
    art, _ = Store(tmp_path).build("collect", 1, {"n": 2}, {}, 0, _produce, code=CODE)
    assert json.loads((art.path / "manifest.json").read_text())["git_commit"] == "0123abcd" * 5
