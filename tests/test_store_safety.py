"""The store never deletes a user's file: gc acts only inside a marked store, quarantines what it cannot account
for, checks every removal; manifests are covered by their own digest; disk and store faults are one clear line."""

import errno
import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from stages import cli
from vipra_jax.artifacts import (
    MANIFEST_DIGEST,
    STORE_MARKER,
    ArtifactCorrupted,
    ArtifactError,
    GcFailed,
    Store,
)
from vipra_jax.code_version import CodeVersion
from vipra_jax.store_env import default_store

CODE = CodeVersion("tests.toy", {"tests.toy": "1" * 64})


def _produce(build_dir: Path, content: bytes = b"hello") -> dict:
    (build_dir / "weights.bin").write_bytes(content)
    return {"loss": 0.5}


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _user_folder(root: Path) -> Path:
    """A user's file shaped like an artifact: `<name>/<16 hex>/img.txt`."""
    d = root / "photos" / "0123456789abcdef"
    d.mkdir(parents=True)
    (d / "img.txt").write_text("a photo")
    return d / "img.txt"


# ---------------------------------------------------------------- where the store is, and whether it is one
def test_an_empty_variable_is_an_error_not_the_current_directory(tmp_path, monkeypatch, capsys):
    photo = _user_folder(tmp_path)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("VIPRA_ARTIFACTS", "")
    before = _tree(tmp_path)
    for cmd in (["gc"], ["gc", "--dry-run"], ["ls"], ["verify"]):
        assert cli.main(["artifacts", *cmd]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [
            "error: $VIPRA_ARTIFACTS is set but empty; unset it (the store is then ./artifacts) or set "
            "it to the store's directory"
        ]
    with pytest.raises(ArtifactError, match="VIPRA_ARTIFACTS is set but empty"):
        default_store()
    monkeypatch.setenv("VIPRA_ARTIFACTS", "  ")
    with pytest.raises(ArtifactError, match="VIPRA_ARTIFACTS is set but empty"):
        default_store()
    assert cli.main(["artifacts", "--store", "", "gc"]) == 2
    assert "store root: an empty path" in capsys.readouterr().err
    assert _tree(tmp_path) == before and photo.read_text() == "a photo"


@pytest.mark.parametrize(
    "module, argv",
    [("evals.latent_analysis", []), ("evals.report_html", []), ("evals.text_probe", ["--pretrain", "0123"])],
)
def test_the_analysis_commands_refuse_an_empty_store_variable_in_one_line(tmp_path, monkeypatch, capsys, module, argv):
    import importlib

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("VIPRA_ARTIFACTS", "")
    assert importlib.import_module(module).main(argv) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "error: $VIPRA_ARTIFACTS is set but empty; unset it (the store is then ./artifacts) or set "
        "it to the store's directory"
    ]
    monkeypatch.delenv("VIPRA_ARTIFACTS")
    assert importlib.import_module(module).main([*argv, "--store", str(tmp_path / "missing")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []  # nothing was created


def test_gc_in_a_folder_that_is_not_a_marked_store_touches_nothing(tmp_path, monkeypatch, capsys):
    photo = _user_folder(tmp_path)
    (tmp_path / ".tmp").mkdir()
    (tmp_path / ".tmp" / "notes-0123456789abcdef-01234567").write_text("mine")  # named like a build, even
    monkeypatch.chdir(tmp_path)
    before = _tree(tmp_path)
    for args in (["--store", ".", "gc", "--dry-run"], ["--store", ".", "gc"], ["--store", str(tmp_path), "gc"]):
        assert cli.main(["artifacts", *args]) == 2
        captured = capsys.readouterr()
        assert "would remove" not in captured.out and "removed" not in captured.out
        (line,) = captured.err.strip().splitlines()
        assert f"not marked as an artifact store (no {STORE_MARKER} file)" in line and "adopt" in line
    with pytest.raises(ArtifactError, match="not marked as an artifact store"):
        Store(tmp_path).gc(work=True, legacy=True, keep=1)
    assert _tree(tmp_path) == before and photo.exists()


@pytest.mark.parametrize("cmd", [["gc"], ["gc", "--dry-run"], ["ls"], ["verify"], ["adopt"]])
def test_a_missing_or_mistyped_store_is_an_error(tmp_path, capsys, cmd):
    Store(tmp_path / "store").build("latent", 1, {}, {}, 0, _produce, code=CODE)
    assert cli.main(["artifacts", "--store", str(tmp_path / "stroe"), *cmd]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert (
        line == f"error: {tmp_path / 'stroe'}: no such store (the directory does not exist); check --store or "
        "$VIPRA_ARTIFACTS"
    )
    assert not (tmp_path / "stroe").exists()


def test_a_new_or_empty_directory_is_marked_by_its_first_build_and_a_used_one_needs_adopt(tmp_path, capsys):
    new = Store(tmp_path / "a" / "b")
    new.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    assert (tmp_path / "a" / "b" / STORE_MARKER).read_text().startswith("vipra-jax artifact store")
    (tmp_path / "empty").mkdir()
    Store(tmp_path / "empty").build("latent", 1, {}, {}, 0, _produce, code=CODE)
    assert Store(tmp_path / "empty").is_marked()

    # a store made before markers: its artifact is there, the marker is not
    old = tmp_path / "old"
    shutil.copytree(tmp_path / "empty", old)
    (old / STORE_MARKER).unlink()
    before = _tree(old)
    with pytest.raises(ArtifactError, match=r"has \.tmp, \.locks, \.verified as a store does, but no \.vipra-store"):
        Store(old).build("latent", 1, {"n": 2}, {}, 0, _produce, code=CODE)
    assert _tree(old) == before
    # a user's folder shaped like an artifact is refused the same way: nothing is written into it
    user = tmp_path / "home"
    _user_folder(user)
    with pytest.raises(ArtifactError, match=r"has photos/0123456789abcdef/ as a store does"):
        Store(user).build("latent", 1, {}, {}, 0, _produce, code=CODE)
    assert sorted(p.name for p in user.iterdir()) == ["photos"]

    assert cli.main(["artifacts", "--store", str(old), "adopt"]) == 0
    assert "now marked as a store (.vipra-store); 0 manifest(s) sealed" in capsys.readouterr().out
    assert Store(old).build("latent", 1, {"n": 2}, {}, 0, _produce, code=CODE)[1]
    assert cli.main(["artifacts", "--store", str(old), "gc"]) == 0
    assert cli.main(["artifacts", "--store", str(old), "adopt"]) == 0
    assert "already marked" in capsys.readouterr().out


def test_the_repository_default_store_is_marked_and_its_marker_tracked():
    root = Path(__file__).resolve().parents[1]
    assert Store(root / "artifacts").is_marked()
    tracked = subprocess.run(
        ["git", "ls-files", "--error-unmatch", f"artifacts/{STORE_MARKER}"], cwd=root, capture_output=True
    )
    assert tracked.returncode == 0, "artifacts/.vipra-store must be committed (see .gitignore)"
    assert f"-not -name {STORE_MARKER}" in (root / "Makefile").read_text()  # `make clean` keeps it


# ---------------------------------------------------------------- gc inside a marked store
def test_gc_quarantines_what_has_files_but_no_manifest_and_deletes_no_user_file(tmp_path, capsys):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    photo = _user_folder(tmp_path)  # a user's folder put into the store
    (art.path / "manifest.json").unlink()  # an artifact whose manifest was deleted
    empty = tmp_path / "latent" / ("e" * 16)
    empty.mkdir()  # an empty folder named like an artifact: nothing to keep
    (tmp_path / ".tmp" / "scratch.txt").write_text("not the store's")
    payload = _tree(art.path)
    assert cli.main(["artifacts", "--store", str(tmp_path), "gc"]) == 0  # no --keep: the default
    out = capsys.readouterr().out
    assert f"moved {photo.parent} -> " in out and f"moved {art.path} -> " in out and f"removed {empty}\n" in out
    qdir = tmp_path / ".quarantine"
    moved = {p.name.rsplit("-", 2)[0]: p for p in qdir.iterdir()}
    assert set(moved) == {f"latent-{art.id}", "photos-0123456789abcdef"}
    assert _tree(moved[f"latent-{art.id}"]) == payload
    assert (moved["photos-0123456789abcdef"] / "img.txt").read_text() == "a photo"
    assert (tmp_path / ".tmp" / "scratch.txt").read_text() == "not the store's"
    assert cli.main(["artifacts", "--store", str(tmp_path), "gc"]) == 0  # the quarantine itself is never pruned
    assert set(p.name for p in qdir.iterdir()) == {p.name for p in moved.values()}


def test_gc_on_a_read_only_store_is_an_error_and_reports_nothing_removed(tmp_path, monkeypatch, capsys):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    leftover = tmp_path / ".tmp" / f"latent-{'f' * 16}-01234567"
    leftover.mkdir()
    (leftover / "half.bin").write_bytes(b"x")
    before = _tree(tmp_path)

    def read_only(path, *a, **k):  # the tests run as root, where chmod stops nothing
        raise OSError(errno.EROFS, "Read-only file system", str(path))

    monkeypatch.setattr(shutil, "rmtree", read_only)
    monkeypatch.setattr(Path, "unlink", read_only)
    monkeypatch.setattr(os, "rename", lambda a, b: read_only(a))
    assert cli.main(["artifacts", "--store", str(tmp_path), "gc", "--keep", "1"]) == 1
    captured = capsys.readouterr()
    assert "removed 0 paths" in captured.out and f"removed {leftover}" not in captured.out
    err = captured.err.strip().splitlines()
    assert (
        err[0] == f"error: {leftover}: removing it failed: the file system is read-only; use a writable store "
        "(--store DIR or VIPRA_ARTIFACTS=DIR)"
    )
    assert err[-1] == "error: gc: 1 removal(s) failed; the store is as listed above"
    with pytest.raises(GcFailed, match=r"gc: 1 removal\(s\) failed \(first: .*read-only"):
        store.gc()
    monkeypatch.undo()
    assert _tree(tmp_path) == before and store.load("latent", art.id)


# ---------------------------------------------------------------- the manifest's own digest
def test_an_edited_metric_is_corrupt_and_the_digest_file_is_sha256sum_format(tmp_path, capsys):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    mpath, dpath = art.path / "manifest.json", art.path / MANIFEST_DIGEST
    assert dpath.read_text() == f"{hashlib.sha256(mpath.read_bytes()).hexdigest()}  manifest.json\n"
    ok = subprocess.run(["sha256sum", "-c", MANIFEST_DIGEST], cwd=art.path, capture_output=True, text=True)
    assert ok.returncode == 0 and "manifest.json: OK" in ok.stdout
    assert MANIFEST_DIGEST not in art.files and art.manifest["store_format"] == 2
    m = json.loads(mpath.read_text())
    m["metrics"]["loss"] = 0.01  # a better number, typed in by hand
    mpath.write_text(json.dumps(m, indent=2, sort_keys=True))
    assert cli.main(["artifacts", "--store", str(tmp_path), "verify"]) == 1
    out = capsys.readouterr().out
    assert f"CORRUPT  latent/{art.id}: {mpath}: sha256 " in out and "the manifest was edited after its build" in out
    assert out.strip().splitlines()[-1] == "0 ok, 1 corrupt"
    with pytest.raises(ArtifactCorrupted, match="does not match manifest.sha256"):
        store.load("latent", art.id)
    dpath.unlink()  # dropping the digest file as well does not make it pass: the manifest says it has one
    with pytest.raises(ArtifactCorrupted, match=r"manifest\.sha256: missing"):
        store.load("latent", art.id)


def test_a_manifest_from_before_digests_loads_is_noted_and_adopt_seals_it(tmp_path, capsys):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    m = json.loads((art.path / "manifest.json").read_text())
    del m["store_format"]
    (art.path / "manifest.json").write_text(json.dumps(m))
    (art.path / MANIFEST_DIGEST).unlink()
    assert store.load("latent", art.id).id == art.id
    base = ["artifacts", "--store", str(tmp_path)]
    assert cli.main([*base, "verify"]) == 0
    out = capsys.readouterr().out
    assert "no manifest.sha256: its manifest predates manifest digests" in out and "`vipra artifacts adopt`" in out
    assert cli.main([*base, "adopt"]) == 0
    assert f"sealed latent/{art.id} (wrote manifest.sha256)" in capsys.readouterr().out
    assert cli.main([*base, "verify"]) == 0 and "predates" not in capsys.readouterr().out
    (art.path / "manifest.json").write_text(json.dumps({**m, "metrics": {"loss": 0.0}}))
    with pytest.raises(ArtifactCorrupted, match="edited after its build"):
        store.load("latent", art.id)


# ---------------------------------------------------------------- damaged manifests and bookkeeping
@pytest.mark.parametrize(
    ("text", "why"),
    [
        ('{"stage": "lat', "not valid JSON"),
        ("[1, 2]", "expected a JSON object, got list"),
        ("null", "expected a JSON object, got NoneType"),
        ("\xff\xfe", "not valid JSON"),
    ],
)
def test_a_truncated_list_or_null_manifest_is_named_and_a_rebuild_sets_it_aside(tmp_path, capsys, text, why):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    (art.path / "manifest.json").write_bytes(text.encode("latin-1"))
    assert cli.main(["artifacts", "--store", str(tmp_path), "verify"]) == 1
    assert f"CORRUPT  latent/{art.id}: {art.path / 'manifest.json'}: {why}" in capsys.readouterr().out
    with pytest.raises(ArtifactError, match=rf"latent: no usable artifact in .*1 damaged \(last: .*{why}.*\); rebuild"):
        store.latest("latent")
    again, built = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)  # what `make data` then does
    assert built and again.path == art.path and store.latest("latent").id == art.id
    assert f"{art.path}: " in capsys.readouterr().err
    (kept,) = (tmp_path / ".quarantine").iterdir()
    assert (kept / "manifest.json").read_bytes() == text.encode("latin-1") and (kept / "weights.bin").exists()


@pytest.mark.parametrize("name", [".locks", ".tmp"])
def test_a_file_where_the_store_keeps_a_folder_is_one_line(tmp_path, name):
    Store(tmp_path).build("latent", 1, {}, {}, 0, _produce, code=CODE)
    shutil.rmtree(tmp_path / name, ignore_errors=True)
    (tmp_path / name).write_text("oops")
    with pytest.raises(
        ArtifactError, match=rf"^{tmp_path / name}: a file where the store keeps its .* \(a directory\)"
    ):
        Store(tmp_path).build("latent", 1, {"n": 2}, {}, 0, _produce, code=CODE)


def test_a_build_into_a_read_only_store_is_one_line(tmp_path, monkeypatch):
    store = Store(tmp_path)
    store.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    real_mkdir, real_open = Path.mkdir, open

    def refuse_mkdir(self, *a, **k):
        if str(tmp_path) in str(self):
            raise OSError(errno.EROFS, "Read-only file system", str(self))
        return real_mkdir(self, *a, **k)

    def refuse_open(file, mode="r", *a, **k):
        if any(c in mode for c in "wax+") and str(tmp_path) in str(file):
            raise OSError(errno.EROFS, "Read-only file system", str(file))
        return real_open(file, mode, *a, **k)

    monkeypatch.setattr(Path, "mkdir", refuse_mkdir)
    monkeypatch.setattr("builtins.open", refuse_open)
    with pytest.raises(ArtifactError, match=r"\.lock: taking the build lock failed: the file system is read-only"):
        store.build("latent", 1, {"n": 2}, {}, 0, _produce, code=CODE)
    shutil.rmtree(tmp_path / ".locks")
    with pytest.raises(ArtifactError, match=r"\.locks: creating the store's lock files folder failed: the file sys"):
        store.build("latent", 1, {"n": 2}, {}, 0, _produce, code=CODE)


def test_disk_full_during_a_build_is_one_line_and_leaves_no_partial_state(tmp_path):
    store = Store(tmp_path)
    art_id = None

    def fills_the_disk(build_dir: Path) -> dict:
        nonlocal art_id
        art_id = build_dir.name.split("-")[1]
        work = store.work_path("latent", art_id)
        (work / "checkpoints" / "4.orbax-checkpoint-tmp-17").mkdir(parents=True)  # half a checkpoint
        (work / "checkpoints" / "4.orbax-checkpoint-tmp-17" / "x").write_bytes(b"partial")
        (build_dir / "weights.bin").write_bytes(b"half")
        raise OSError(errno.ENOSPC, "No space left on device", str(build_dir / "weights.bin"))

    with pytest.raises(ArtifactError, match=r"weights\.bin: building latent/\w+ failed: no space left on the device"):
        store.build("latent", 1, {}, {}, 0, fills_the_disk, code=CODE)
    assert list((tmp_path / ".tmp").iterdir()) == [] and not (tmp_path / ".work" / "latent" / art_id).exists()
    assert store.list() == []

    def keeps_a_checkpoint(build_dir: Path) -> dict:  # finished checkpoints stay: the next build resumes
        work = store.work_path("latent", art_id)
        (work / "checkpoints" / "2").mkdir(parents=True)
        (work / "checkpoints" / "2" / "state").write_bytes(b"done")
        raise OSError(errno.ENOSPC, "No space left on device", "x")

    with pytest.raises(ArtifactError, match="no space left"):
        store.build("latent", 1, {}, {}, 0, keeps_a_checkpoint, code=CODE)
    assert (tmp_path / ".work" / "latent" / art_id / "checkpoints" / "2" / "state").read_bytes() == b"done"


# ---------------------------------------------------------------- disk full in the commands that write
def _enospc_under(root: Path, monkeypatch, suffixes=(".mcap",)):
    """Path.write_bytes fails with ENOSPC for files under `root` ending in `suffixes`, as a full disk does."""
    real = Path.write_bytes

    def full(self, data):
        if str(self).startswith(str(root)) and self.suffix in suffixes:
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full)


def test_disk_full_while_a_stage_writes_its_episodes_is_one_line(tmp_path, monkeypatch, capsys):
    """The runner writes every stage's payload (collect's episodes too) through Store.build."""
    import toy_stages

    store = tmp_path / "store"
    _enospc_under(store, monkeypatch)
    argv = ["--preset", "tiny", "--collect.video_episodes_per_task", "1", "--store", str(store)]
    assert toy_stages.VIDEOS.main(argv) == 2
    *progress, line = capsys.readouterr().err.strip().splitlines()
    assert all(p.startswith("[toy_videos] ") for p in progress)  # the progress log, then one error line
    assert (
        line.startswith(f"error: {store / '.tmp'}/toy_videos-") and "episode_000000.mcap: building toy_videos/" in line
    )
    assert line.endswith(
        "failed: no space left on the device; free some space (or use a store on another disk) and run it again"
    )
    assert list((store / ".tmp").iterdir()) == [] and Store(store).list() == []
    monkeypatch.undo()
    assert toy_stages.VIDEOS.main(argv) == 0  # with space again it builds


def test_a_stage_with_an_empty_store_variable_is_one_line(tmp_path, monkeypatch, capsys):
    import toy_stages

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("VIPRA_ARTIFACTS", "")
    assert toy_stages.VIDEOS.main(["--preset", "tiny"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "error: $VIPRA_ARTIFACTS is set but empty; unset it (the store is then ./artifacts) or set it to the store's "
        "directory"
    ]
    assert list(tmp_path.iterdir()) == []


def test_collect_max_steps_names_the_real_limit():
    from vipra_jax import config as C

    with pytest.raises(C.ConfigError, match=r"^collect\.max_steps: 1000000000000; expected from 1 to 2\*\*31 - 1$"):
        C.override(C.preset("tiny"), {"collect.max_steps": 10**12})
    with pytest.raises(C.ConfigError, match=r"collect\.max_steps: 0; expected from 1 to 2\*\*31 - 1"):
        C.override(C.preset("tiny"), {"collect.max_steps": 0})
    assert C.override(C.preset("tiny"), {"collect.max_steps": 2**31 - 1}).collect.max_steps == 2**31 - 1


def test_disk_full_during_an_ingest_is_one_line(tmp_path, monkeypatch, capsys):
    from lerobot_fixtures import write_v30

    root = write_v30(tmp_path / "ds")
    store = tmp_path / "store"
    _enospc_under(store, monkeypatch)
    assert cli.main(["ingest", "lerobot", str(root), "--store", str(store), "--preset", "tiny"]) == 2
    *progress, line = capsys.readouterr().err.strip().splitlines()
    assert all(p.startswith("[ingest] ") for p in progress)  # the progress log, then one error line
    assert "videos_000000.mcap: building videos/" in line and "no space left on the device" in line
    assert list((store / ".tmp").iterdir()) == [] and Store(store).list() == []


def test_disk_full_during_an_export_is_one_line_and_leaves_no_temp_sibling(tmp_path, monkeypatch, capsys):
    from episodes import make_episode

    from vipra_jax.data import encode_episode

    store = Store(tmp_path / "store")

    def produce(d):
        (d / "episodes").mkdir()
        (d / "episodes" / "videos_000000.mcap").write_bytes(encode_episode(make_episode(6, 16, actions=False)))
        return {}

    art, _ = store.build("videos", 1, {}, {}, 0, produce, code=CODE)
    out = tmp_path / "exported"
    import pyarrow.parquet as pq

    def full(table, where, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(where))

    monkeypatch.setattr(pq, "write_table", full)
    assert cli.main(["export", "lerobot", art.id, str(out), "--store", str(store.root)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("error: ") and f"exporting to {out} failed: no space left on the device" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]  # no OUT, no .exported.<hex>.tmp


def test_the_leftover_of_a_killed_export_is_removed_by_the_next_and_nothing_else(tmp_path, capsys):
    import platform
    import subprocess as sp

    from episodes import make_episode

    from vipra_jax.data import encode_episode
    from vipra_jax.data.lerobot_export import OWNER

    store = Store(tmp_path / "store")

    def produce(d):
        (d / "episodes").mkdir()
        (d / "episodes" / "videos_000000.mcap").write_bytes(encode_episode(make_episode(6, 16, actions=False)))
        return {}

    art, _ = store.build("videos", 1, {}, {}, 0, produce, code=CODE)
    gone = sp.Popen(["true"])
    gone.wait()  # a process that has exited: its pid names no one now
    host = platform.node()
    dead = tmp_path / ".out.0123abcd.tmp"  # what a killed export leaves (its owner record inside)
    live = tmp_path / ".out.89abcdef.tmp"  # an export still running (this process)
    foreign = tmp_path / ".out.deadbeef.tmp"  # no owner record: not known to be ours
    for d, owner in ((dead, f"{gone.pid} {host}"), (live, f"{os.getpid()} {host}"), (foreign, None)):
        d.mkdir()
        (d / "part.parquet").write_bytes(b"x")
        if owner:
            (d / OWNER).write_text(owner + "\n")
    assert cli.main(["export", "lerobot", art.id, str(tmp_path / "out"), "--store", str(store.root)]) == 0
    assert "the leftover of an export that was killed" in capsys.readouterr().err
    assert not dead.exists() and live.exists() and foreign.exists()
    assert not (tmp_path / "out" / OWNER).exists() and (tmp_path / "out" / "meta" / "info.json").is_file()


# TensorStore's text for a checkpoint write that found the disk full (as Orbax raised it on a 512 KiB tmpfs)
TENSORSTORE_FULL = (
    'RESOURCE_EXHAUSTED: Error writing "w/0.0" in OCDBT database at local file "{d}/1.orbax-checkpoint-tmp/default.'
    'orbax-checkpoint-tmp/ocdbt.process_0/": Failed writing: "{d}/x": Failed to write 465526 bytes to file 4: No '
    "space left on device [os_error_code='28']"
)


def test_a_checkpoint_write_on_a_full_disk_is_one_line_and_its_partial_checkpoint_goes(tmp_path):
    store = Store(tmp_path)

    def orbax_runs_out_of_space(build_dir: Path) -> dict:
        ckpts = store.work_path("latent", build_dir.name.split("-")[1]) / "checkpoints"
        (ckpts / "1.orbax-checkpoint-tmp" / "default.orbax-checkpoint-tmp").mkdir(parents=True)
        (ckpts / "1.orbax-checkpoint-tmp" / "default.orbax-checkpoint-tmp" / "d").write_bytes(b"partial")
        raise ValueError(TENSORSTORE_FULL.format(d=ckpts))

    with pytest.raises(ArtifactError, match=r"ocdbt\.process_0/: building latent/\w+ failed: no space left on the d"):
        store.build("latent", 1, {}, {}, 0, orbax_runs_out_of_space, code=CODE)
    assert list((tmp_path / ".work" / "latent").iterdir()) == [] and list((tmp_path / ".tmp").iterdir()) == []

    def another_value_error(build_dir: Path) -> dict:
        raise ValueError("a bug, not the disk")

    with pytest.raises(ValueError, match="a bug, not the disk"):  # only disk-full is turned into a line
        store.build("latent", 1, {}, {}, 0, another_value_error, code=CODE)


def test_orbax_disk_full_log_records_are_dropped_and_others_kept():
    import logging

    from vipra_jax.train.checkpoint import DiskFullNoise

    noise = DiskFullNoise()

    def record(msg, exc=None):
        return logging.LogRecord("absl", logging.ERROR, __file__, 1, msg, None, (type(exc), exc, None) if exc else None)

    full = ValueError(TENSORSTORE_FULL.format(d="/s"))
    wrapped = RuntimeError("Save Finalize thread (save_finalize) failed")
    wrapped.__cause__ = full
    assert not noise.filter(record(f"_SignalingThread.run() raised an exception: {full}"))
    assert not noise.filter(record("Failed to run 3 Handler Commit operations", wrapped))  # the cause says it
    assert noise.filter(record("Failed to run 3 Handler Commit operations", RuntimeError("permission denied")))
    assert noise.filter(record("Finished saving checkpoint to `/s/1`."))


def _fails_before_a_checkpoint(cfg, inputs, seed, *, work_dir):
    from vipra_jax.config import ConfigError

    (work_dir / "tensorboard").mkdir()  # what a training run sets up before its first step
    raise ConfigError("pretrain.model.dim: 0; expected at least 1")


def test_a_failed_training_build_leaves_no_empty_work_directory(tmp_path, capsys):
    from stages.runner import Stage

    stage = Stage("toy_train", 1, ("data",), {}, _fails_before_a_checkpoint, resumable=True)
    assert stage.main(["--preset", "tiny", "--store", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == "error: pretrain.model.dim: 0; expected at least 1"
    assert list((tmp_path / ".work" / "toy_train").iterdir()) == []  # no empty .work/toy_train/<id>/ left behind
    assert list((tmp_path / ".tmp").iterdir()) == []


def test_a_file_where_the_work_folder_belongs_is_one_line_and_verified_records_are_optional(tmp_path):
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    (tmp_path / ".work").write_text("oops")
    with pytest.raises(ArtifactError, match=rf"^{tmp_path / '.work'}: a file where the store keeps its checkpoints"):
        store.work_path("latent", art.id)
    shutil.rmtree(tmp_path / ".verified")
    (tmp_path / ".verified").write_text("oops")  # records are a cache: a load without them rehashes
    assert store.load("latent", art.id).id == art.id


def test_infinity_in_an_edited_recipe_is_corrupt_not_a_traceback(tmp_path):
    """Found by the manifest fuzzer: json reads `Infinity`, the id's canonical JSON refuses it."""
    store = Store(tmp_path)
    art, _ = store.build("latent", 1, {}, {}, 0, _produce, code=CODE)
    text = (art.path / "manifest.json").read_text().replace('"config": {}', '"config": {"lr": Infinity}')
    (art.path / "manifest.json").write_text(text)
    with pytest.raises(ArtifactCorrupted, match=r"manifest\.json: the recipe cannot be hashed \(Out of range float"):
        store.load("latent", art.id)
