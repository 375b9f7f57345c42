"""benchmarks/carry_parts.py: a file split here, carried a part per call, stashed and joined there, verified."""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import carry_parts  # noqa: E402
from carry_parts import PartsError  # noqa: E402


def _file(tmp_path: Path, size: int, name="big.whl") -> Path:
    path = tmp_path / name
    path.write_bytes(os.urandom(size))
    return path


def _carry(parts_dir: Path, names, call_dir: Path) -> Path:
    """What one device call holds: the index and the named parts (the rest of the tree left behind)."""
    call_dir.mkdir(parents=True)
    for n in ["index.json", *names]:
        (call_dir / n).write_bytes((parts_dir / n).read_bytes())
    return call_dir


def test_split_carry_in_three_calls_join_is_the_file(tmp_path):
    src = _file(tmp_path, 2_600_000)
    index = carry_parts.split(src, tmp_path / "parts", part_mib=1)
    assert [p["name"] for p in index["parts"]] == ["part-000", "part-001", "part-002"]
    assert [p["size"] for p in index["parts"]] == [1 << 20, 1 << 20, 2_600_000 - 2 * (1 << 20)]
    stash = tmp_path / "machine" / "stash"
    for i, names in enumerate((["part-000"], ["part-002"], ["part-001"])):  # any order, one part a call
        assert carry_parts.stash(_carry(tmp_path / "parts", names, tmp_path / f"call{i}"), stash) == names
    assert carry_parts.missing(stash) == []
    out = carry_parts.join(stash, tmp_path / "machine" / "dl")
    assert out.name == "big.whl" and out.read_bytes() == src.read_bytes()
    assert hashlib.sha256(out.read_bytes()).hexdigest() == index["sha256"]
    assert carry_parts.join(stash, tmp_path / "machine" / "dl") == out  # joining again: the same file, kept


def test_join_names_the_missing_parts_and_writes_nothing(tmp_path):
    src = _file(tmp_path, 3_500_000)
    carry_parts.split(src, tmp_path / "parts", part_mib=1)
    stash = tmp_path / "stash"
    carry_parts.stash(_carry(tmp_path / "parts", ["part-001"], tmp_path / "c"), stash)
    assert carry_parts.missing(stash) == ["part-000", "part-002", "part-003"]
    with pytest.raises(PartsError, match=r"3 of 4 parts missing: part-000, part-002, part-003"):
        carry_parts.join(stash, tmp_path / "dl")
    assert not (tmp_path / "dl" / "big.whl").exists()


def test_a_corrupt_part_is_refused_at_stash_and_at_join(tmp_path):
    src = _file(tmp_path, 2_200_000)
    carry_parts.split(src, tmp_path / "parts", part_mib=1)
    call = _carry(tmp_path / "parts", ["part-000", "part-001", "part-002"], tmp_path / "c")
    data = bytearray((call / "part-001").read_bytes())
    data[100] ^= 0xFF
    (call / "part-001").write_bytes(bytes(data))
    with pytest.raises(PartsError, match=r"part-001: sha256 differs .*corrupt part"):
        carry_parts.stash(call, tmp_path / "stash")
    (call / "part-002").write_bytes((call / "part-002").read_bytes()[:-1])  # cut short in transfer
    with pytest.raises(PartsError, match=r"part-002: \d+ bytes, expected \d+"):
        carry_parts._check_part(call / "part-002", carry_parts.read_index(call)["parts"][2])
    # a part corrupted after it was stashed (same size) is caught when joining, and no file is left behind
    stash = tmp_path / "stash2"
    carry_parts.stash(_carry(tmp_path / "parts", ["part-000", "part-001", "part-002"], tmp_path / "c2"), stash)
    good = (stash / "part-000").read_bytes()
    (stash / "part-000").write_bytes(bytes([good[0] ^ 1]) + good[1:])
    with pytest.raises(PartsError, match=r"part-000: sha256 differs"):
        carry_parts.join(stash, tmp_path / "dl")
    assert list((tmp_path / "dl").iterdir()) == []


def test_join_never_overwrites_a_different_file_and_stash_keeps_another_files_parts(tmp_path):
    a, b = _file(tmp_path, 1_500_000, "a.whl"), _file(tmp_path, 1_500_000, "b.whl")
    carry_parts.split(a, tmp_path / "pa", part_mib=1)
    carry_parts.split(b, tmp_path / "pb", part_mib=1)
    stash = tmp_path / "stash"
    carry_parts.stash(_carry(tmp_path / "pa", ["part-000", "part-001"], tmp_path / "c1"), stash)
    with pytest.raises(PartsError, match=r"holds parts of a\.whl .*not of b\.whl"):
        carry_parts.stash(_carry(tmp_path / "pb", ["part-000"], tmp_path / "c2"), stash)
    (tmp_path / "dl").mkdir()
    (tmp_path / "dl" / "a.whl").write_bytes(b"something else")
    with pytest.raises(PartsError, match=r"a\.whl: exists and differs"):
        carry_parts.join(stash, tmp_path / "dl")
    assert (tmp_path / "dl" / "a.whl").read_bytes() == b"something else"


def test_bad_index_and_bad_arguments_are_one_clear_line(tmp_path):
    with pytest.raises(PartsError, match=r"index.json: no index"):
        carry_parts.read_index(tmp_path)
    (tmp_path / "index.json").write_text("{not json")
    with pytest.raises(PartsError, match=r"index.json: not JSON"):
        carry_parts.read_index(tmp_path)
    (tmp_path / "index.json").write_text(json.dumps({"name": "../x", "size": 0, "sha256": "", "parts": []}))
    with pytest.raises(PartsError, match=r"field 'name' must be a plain file name"):
        carry_parts.read_index(tmp_path)
    (tmp_path / "index.json").write_text(json.dumps({"name": "x", "size": 5, "sha256": "", "parts": []}))
    with pytest.raises(PartsError, match=r"do not add up to the file's 5 bytes"):
        carry_parts.read_index(tmp_path)
    src = _file(tmp_path, 10)
    with pytest.raises(PartsError, match=r"--part-mib must be > 0"):
        carry_parts.split(src, tmp_path / "p", part_mib=0)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(PartsError, match=r"full is not empty"):
        carry_parts.split(src, tmp_path / "full")


def test_command_line_round_trip_and_error_exit(tmp_path):
    src = _file(tmp_path, 1_300_000)
    script = str(ROOT / "benchmarks" / "carry_parts.py")

    def cli(*args):
        return subprocess.run([sys.executable, script, *map(str, args)], capture_output=True, text=True, timeout=60)

    r = cli("split", src, tmp_path / "parts", "--part-mib", "1")
    assert r.returncode == 0 and "into 2 parts" in r.stdout
    call = _carry(tmp_path / "parts", ["part-000"], tmp_path / "c")
    r = cli("stash", call, tmp_path / "stash")
    assert r.returncode == 0 and "still missing: part-001" in r.stdout
    r = cli("join", tmp_path / "stash", tmp_path / "dl")
    assert (
        r.returncode == 2 and r.stderr.strip() == f"carry_parts: {tmp_path / 'stash'}: 1 of 2 parts missing: part-001"
    )
    cli("stash", _carry(tmp_path / "parts", ["part-001"], tmp_path / "c2"), tmp_path / "stash")
    assert "2 of 2 parts; missing: none" in cli("status", tmp_path / "stash").stdout
    r = cli("join", tmp_path / "stash", tmp_path / "dl")
    assert r.returncode == 0 and (tmp_path / "dl" / "big.whl").read_bytes() == src.read_bytes()
