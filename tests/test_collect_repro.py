"""benchmarks/collect_repro.py: two collects compared file by file (on fake collects and manifests), bad inputs."""

import json
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import collect_repro  # noqa: E402


def _manifest(stage, id_, files, success=None, device="cpu"):
    return {
        "stage": stage,
        "id": id_,
        "host": {"device": device},
        "files": {n: {"bytes": 1, "sha256": h} for n, h in files.items()},
        "payload_digest": "|".join(f"{n}:{h}" for n, h in sorted(files.items())),
        "metrics": {"build_seconds": 1.0, **{f"success/{k}": v for k, v in (success or {}).items()}},
    }


def _put(root: Path, m: dict) -> Path:
    d = root / m["stage"] / m["id"]
    d.mkdir(parents=True)
    (d / "manifest.json").write_text(json.dumps(m))
    return d / "manifest.json"


def test_two_cards_demos_compared_file_by_file(tmp_path, capsys):
    a = _put(
        tmp_path / "h100",
        _manifest(
            "demos", "3c62", {"e0.mcap": "aa", "e1.mcap": "bb", "index.json": "cc"}, {"w/spoon": 1.0}, "gpu:H100"
        ),
    )
    _put(
        tmp_path / "h200" / "store",
        _manifest(
            "demos", "e757", {"e0.mcap": "aa", "e1.mcap": "bx", "index.json": "cy"}, {"w/spoon": 0.9}, "gpu:H200"
        ),
    )
    rows = collect_repro.main(["compare", str(a), str(tmp_path / "h200"), "--out", str(tmp_path / "r.jsonl")])
    (row,) = rows
    assert (row["stage"], row["files"], row["identical"], row["payload_equal"]) == ("demos", 3, 1, False)
    assert row["differ"] == ["e1.mcap", "index.json"] and row["same_recipe"] is False
    assert row["devices"] == ["gpu:H100", "gpu:H200"] and row["success"] == [{"w/spoon": 1.0}, {"w/spoon": 0.9}]
    assert "a-b demos: 1 of 3 files identical (different ids: another recipe)" in capsys.readouterr().out
    assert json.loads((tmp_path / "r.jsonl").read_text()) == row


FAKE_COLLECT = textwrap.dedent(
    """
    import json, os, sys
    from pathlib import Path
    args = sys.argv[1:]
    store, seed = Path(args[args.index("--store") + 1]), args[args.index("--seed") + 1]
    # demos repeat (their hash is the seed's); videos do not (the process's pid enters them)
    for stage, h in (("demos", "d" + seed), ("videos", "v" + seed + str(os.getpid()))):
        d = store / stage / ("id" + seed)
        d.mkdir(parents=True)
        files = {"ep.mcap": {"bytes": 1, "sha256": h}}
        m = {"stage": stage, "id": "id" + seed, "files": files, "payload_digest": "ep.mcap:" + h}
        m["metrics"] = {"success/w/x": 1.0}
        (d / "manifest.json").write_text(json.dumps(m))
    (store / "xla_flags.txt").write_text(os.environ.get("XLA_FLAGS", ""))
    """
)


def test_run_builds_two_stores_at_once_with_the_flags_and_compares_them_and_against(tmp_path, monkeypatch):
    fake = tmp_path / "fake_collect.py"
    fake.write_text(FAKE_COLLECT)
    monkeypatch.setenv("XLA_FLAGS", "--base_flag")
    chain = tmp_path / "chain"  # the chain's own store: the same demos, other videos
    _put(chain, _manifest("demos", "id1", {"ep.mcap": "d1"}))
    _put(chain, _manifest("videos", "id1", {"ep.mcap": "other"}))
    _put(chain, _manifest("demos", "id0", {"ep.mcap": "d0"}))  # another seed beside it does not confuse the lookup
    rows = collect_repro.run(tmp_path / "rep", ["--seed", "1"], "--det=true", chain, (sys.executable, str(fake)))
    by = {(r["pair"], r["stage"]): r for r in rows}
    assert by[("a-b", "demos")]["payload_equal"] and by[("a-b", "demos")]["identical"] == 1
    assert not by[("a-b", "videos")]["payload_equal"] and by[("a-b", "videos")]["identical"] == 0
    assert by[("a-against", "demos")]["payload_equal"] and by[("b-against", "demos")]["payload_equal"]
    assert not by[("a-against", "videos")]["payload_equal"]
    assert len(rows) == 6 and {r["xla_flags"] for r in rows} == {"--base_flag --det=true"}
    for r in ("a", "b"):
        assert (tmp_path / "rep" / r / "xla_flags.txt").read_text() == "--base_flag --det=true"
    with pytest.raises(SystemExit, match=r"rep/a is not empty; run needs fresh stores"):
        collect_repro.run(tmp_path / "rep", ["--seed", "1"], command=(sys.executable, str(fake)))
    with pytest.raises(SystemExit, match=r"--against .*: no videos/id2 \(the same recipe\)"):
        collect_repro.run(tmp_path / "rep2", ["--seed", "2"], against=chain, command=(sys.executable, str(fake)))
    with pytest.raises(SystemExit, match=r"rep3/a: collect failed \(exit 1\), log .*rep3/a.log"):
        collect_repro.run(tmp_path / "rep3", ["--no-seed"], command=(sys.executable, str(fake)))


@pytest.mark.parametrize(
    "setup, argv, message",
    [
        (None, ["compare", "nowhere", "nowhere"], "nowhere: no such store, pack or manifest file"),
        ("text", ["compare", "m.json", "m.json"], "m.json: not a readable manifest"),
        ("pretrain", ["compare", "m.json", "m.json"], "m.json: not a manifest of one of videos, demos"),
        ("two", ["compare", "s", "s"], "s/demos: 2 artifacts (a1, b2); expected one"),
        ("empty", ["compare", "s", "s"], "s: no videos or demos artifact"),
        ("disjoint", ["compare", "s", "t"], "share no stage"),
        (None, ["run", "--dir", "d"], "run needs collect's arguments after --"),
    ],
)
def test_bad_input_is_one_line(tmp_path, monkeypatch, setup, argv, message):
    monkeypatch.chdir(tmp_path)
    if setup == "text":
        Path("m.json").write_text("{not json")
    elif setup == "pretrain":
        Path("m.json").write_text(json.dumps(_manifest("pretrain", "x", {})))
    elif setup == "two":
        _put(Path("s"), _manifest("demos", "a1", {}))
        _put(Path("s"), _manifest("demos", "b2", {}))
    elif setup == "empty":
        Path("s").mkdir()
    elif setup == "disjoint":
        _put(Path("s"), _manifest("demos", "a1", {}))
        _put(Path("t"), _manifest("videos", "b2", {}))
    with pytest.raises(SystemExit) as e:
        collect_repro.main(argv)
    assert message in str(e.value) and "\n" not in str(e.value)
