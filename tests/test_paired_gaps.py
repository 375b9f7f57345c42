"""benchmarks/paired_gaps.py: paired differences from committed or packed episodes files, and its bad inputs."""

import gzip
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import paired_gaps  # noqa: E402

# grid, two tasks, two layouts each, two repeats of a layout: (task, layout) -> per-repeat success
A = {("spoon_on_towel", 0): [1, 1], ("spoon_on_towel", 1): [1, 0], ("stack_cube", 0): [0, 0], ("stack_cube", 1): [1, 1]}
B = {("spoon_on_towel", 0): [0, 1], ("spoon_on_towel", 1): [0, 0], ("stack_cube", 0): [0, 0], ("stack_cube", 1): [0, 1]}


def _rows(table, variant="grid"):
    return [
        {"variant": variant, "task": t, "episode": e, "repeat": r, "success": float(s), "grasp": 1.0}
        for (t, e), reps in table.items()
        for r, s in enumerate(reps)
    ]


def _write(path: Path, rows) -> Path:
    text = "".join(json.dumps(r) + "\n" for r in rows)
    if path.suffix == ".gz":
        with gzip.open(path, "wt") as f:
            f.write(text)
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return path


def test_the_paired_difference_of_known_episodes_from_a_folder_and_a_gzip(tmp_path, capsys):
    # per layout differences: spoon [1,0] [1,0] -> task mean .5, cluster means equal (variance 0);
    # stack [0,0] [1,0] -> task mean .25, cluster means 0 and .5 (variance .125 / 2 layouts)
    # diff = (.5 + .25) / 2 = .375; half width = 1.96 * sqrt(.0625) / 2 = .245
    _write(tmp_path / "eval_a" / "episodes.jsonl", _rows(A) + _rows({("spoon_on_towel", 0): [1]}, "held_out"))
    gz = _write(tmp_path / "b.episodes.jsonl.gz", _rows(B))
    rows = paired_gaps.main(
        [
            f"vipra-lr3e-4={tmp_path / 'eval_a'}",
            f"scratch={gz}",
            "--diff",
            "vipra-lr3e-4-scratch",
            "--out",
            str(tmp_path / "rows.jsonl"),
        ]
    )
    grid, held = rows
    assert (grid["a"], grid["b"], grid["variant"], grid["paired"]) == ("vipra-lr3e-4", "scratch", "grid", True)
    assert grid["diff"] == 37.5 and grid["pairs"] == 8 and grid["clusters"] == 4
    assert grid["lo"] == pytest.approx(37.5 - 24.5, abs=0.01) and grid["hi"] == pytest.approx(37.5 + 24.5, abs=0.01)
    assert held == {
        "a": "vipra-lr3e-4",
        "b": "scratch",
        "variant": "held_out",
        "metric": "success",
        "paired": False,
        "why": "scratch has no held_out episodes",
    }
    out = capsys.readouterr().out
    assert "| vipra-lr3e-4 − scratch | **+37.5 [+13.0, +62.0]** | not paired: scratch has no held_out episodes |" in out
    assert [json.loads(line) for line in (tmp_path / "rows.jsonl").read_text().splitlines()] == rows


def test_a_metric_other_than_success_and_episodes_that_differ(tmp_path, capsys):
    a = _write(tmp_path / "a.jsonl", _rows(A))
    b = _write(tmp_path / "b.jsonl", _rows(B))
    fewer = _write(tmp_path / "c.jsonl", _rows(B)[:-1])
    rows = paired_gaps.main([f"a={a}", f"b={b}", f"c={fewer}", "--diff", "b-a", "--diff", "a-c", "--metric", "grasp"])
    assert rows[0]["diff"] == 0.0 and rows[0]["lo"] == rows[0]["hi"] == 0.0  # grasp is 1 everywhere
    assert rows[1] == {
        "a": "a",
        "b": "c",
        "variant": "grid",
        "metric": "grasp",
        "paired": False,
        "why": "the two evaluations' episodes differ (task, episode, repeat)",
    }
    assert "| b − a | +0.0 [+0.0, +0.0] |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "make, args, message",
    [
        (None, ["a=missing.jsonl", "--diff", "a-a"], "missing.jsonl: no such file or folder"),
        ("dir", ["a=empty_dir", "--diff", "a-a"], "empty_dir: no episodes.jsonl or episodes.jsonl.gz"),
        ("bad", ["a=bad.jsonl", "--diff", "a-a"], "bad.jsonl:2: not a JSON line"),
        ("nokey", ["a=nokey.jsonl", "--diff", "a-a"], "nokey.jsonl:1: episode row lacks repeat"),
        ("good", ["a=good.jsonl", "--diff", "a-b"], "--diff 'a-b': expected a-b with a and b among a"),
        ("good", ["good.jsonl", "--diff", "a-a"], "'good.jsonl': expected name=path"),
        ("good", ["a=good.jsonl", "a=good.jsonl", "--diff", "a-a"], "a name is given twice"),
    ],
)
def test_bad_input_is_one_line_naming_what_and_where(tmp_path, monkeypatch, make, args, message):
    monkeypatch.chdir(tmp_path)
    if make == "dir":
        (tmp_path / "empty_dir").mkdir()
    elif make == "bad":
        (tmp_path / "bad.jsonl").write_text(json.dumps(_rows(A)[0]) + "\n{not json\n")
    elif make == "nokey":
        (tmp_path / "nokey.jsonl").write_text(json.dumps({"variant": "grid", "task": "x", "episode": 0}) + "\n")
    elif make == "good":
        _write(tmp_path / "good.jsonl", _rows(A))
    with pytest.raises(SystemExit) as e:
        paired_gaps.main(args)
    assert message in str(e.value) and "\n" not in str(e.value)
