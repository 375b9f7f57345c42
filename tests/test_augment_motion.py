"""benchmarks/augment_motion.py: independent crops of frames t-1 and t put a difference between them that is not
the motion; one draw for both keeps the motion's difference."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import augment_motion as M  # noqa: E402


@pytest.mark.slow
def test_together_keeps_the_frame_difference_and_each_drowns_it(collected):
    _, _, demos = collected
    pairs = M.frame_pairs(demos, 64, seed=0)
    assert pairs.dtype == np.uint8 and pairs.shape[1:] == (2, 64, 64, 3) and 0 < len(pairs) <= 64
    assert len({p.tobytes() for p in pairs}) == len(pairs)  # drawn without replacement
    rows = M.measure(pairs, seed=0)
    by = {(r["augment"], r["frames"]): r for r in rows}
    assert list(by) == [("none", "-"), ("crop", "each"), ("crop", "together")] + [
        ("crop + colour", "each"),
        ("crop + colour", "together"),
        ("shift 4 px", "each"),
        ("shift 4 px", "together"),
    ]
    none = by["none", "-"]
    assert none["corr_with_motion"] == pytest.approx(1.0) and none["still_mean_abs_diff"] == 0
    for aug in ("crop", "crop + colour", "shift 4 px"):
        each, together = by[aug, "each"], by[aug, "together"]
        assert together["still_mean_abs_diff"] == 0  # one draw for both frames: a still frame stays still
        assert each["still_mean_abs_diff"] > 0.5  # two draws: the augmentation alone moves the picture
        # one draw: what lies between the two frames is the motion (as frame t's view shows it); two: mostly not
        assert together["corr_with_motion"] > 0.97 and each["corr_with_motion"] < 0.7
        assert each["mean_abs_diff"] > together["mean_abs_diff"]
    assert "| crop | together | " in M.table(rows)


@pytest.mark.slow
def test_the_command_prints_the_table_and_appends_rows(collected, tmp_path, capsys):
    store, _, demos = collected
    out = tmp_path / "rows.jsonl"
    assert M.main(["--store", str(store.root), "--demos", demos.id[:8], "--pairs", "16", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"demos/{demos.id}: 16 frame pairs") and "| crop + colour | each |" in text
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == 7 and {r["demos"] for r in rows} == {demos.id} and {r["pairs"] for r in rows} == {16}
    assert M.main(["--store", str(store.root), "--demos", "ffffffff"]) == 2
    assert capsys.readouterr().err.strip() == f"error: demos/ffffffff: no artifact id starts with this in {store.root}"
