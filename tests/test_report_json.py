"""benchmarks/report_json.py on the tiny store: the committed JSON holds the report's tables, each policy's
validation chunk MSE, the upstream code statistics and every stage's build time; it never overwrites a file."""

import importlib.util
import json
from pathlib import Path

import pytest

from stages import evaluate
from stages.runner import build
from vipra_jax import config as C

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("report_json", ROOT / "benchmarks" / "report_json.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_report_json_gathers_tables_policies_and_stage_times(evaluated, tmp_path, capsys):
    store, ev = evaluated
    rep = build(evaluate.REPORT, C.preset("tiny"), 0, store, {"vipra_fm": ev})
    mod = _script()
    out = tmp_path / "report.json"
    argv = ["--store", str(store.root), "--report", rep.id, "--preset", "tiny", "--out", str(out)]
    assert mod.main(argv) == 0
    got = json.loads(out.read_text())
    assert got["tables"] == json.loads(rep.file("report.json").read_text())
    assert got["report"] == f"report/{rep.id}" and got["preset"] == "tiny" and got["card"] == "2-core CPU"
    pol = store.find(ev.inputs["policy"])
    val = json.loads(pol.file("eval.json").read_text())["validation"]
    assert got["policies"]["vipra_fm"] == {
        "artifact": f"finetune/{pol.id}",
        "validation": val,
        "train": {k: v for k, v in pol.metrics.items() if k.startswith("train/")},
    }
    assert val["action_mse"] > 0
    stages = {r["stage"] for r in got["stage_times"]}
    assert {
        "videos",
        "latent",
        "labels",
        "tokenizer",
        "image_tokens",
        "pretrain",
        "finetune",
        "eval",
        "report",
    } <= stages
    assert all(r["build_seconds"] > 0 for r in got["stage_times"])
    assert got["lam_codes"]["unique_codes"] >= 1 and "psnr" in got["tokenizer_eval"]
    assert got["gaps"] == {} and "ViPRA-FM − Scratch-FM" not in capsys.readouterr().out  # no Scratch column here
    # an existing file is never overwritten; a store without the report says so in one line
    before = out.read_text()
    assert mod.main(argv) == 2 and out.read_text() == before
    assert "exists; not overwritten" in capsys.readouterr().err
    empty = tmp_path / "empty"
    assert mod.main(["--store", str(empty), "--preset", "tiny", "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"--store {empty}: report: no artifact") and "\n" not in err


def test_gaps_say_whether_the_intervals_are_apart():
    mod = _script()

    def col(rate, lo, hi):
        return {"table": {"grid": {"average": {"success": {"rate": rate, "lo": lo, "hi": hi}}}}}

    apart = mod.gaps({"ViPRA-FM": col(0.6, 0.5, 0.7), "Scratch-FM": col(0.3, 0.2, 0.4)})
    assert apart["grid"]["points"] == 30.0 and apart["grid"]["intervals_apart"] is True
    overlap = mod.gaps({"ViPRA-FM": col(0.45, 0.35, 0.55), "Scratch-FM": col(0.4, 0.3, 0.5)})
    assert overlap["grid"]["points"] == 5.0 and overlap["grid"]["intervals_apart"] is False
    assert mod.gaps({"ViPRA-FM": col(0.5, 0.4, 0.6)}) == {}
    # the report's paired interval joins its variant's row; another pair's or variant's does not
    pair = {"diff": 0.05, "lo": 0.01, "hi": 0.09, "pairs": 960, "clusters": 96}
    rows = [
        {"a": "ViPRA-FM", "b": "Scratch-FM", "variant": "grid", "paired": pair},
        {"a": "Baseline-FM", "b": "Scratch-FM", "variant": "grid", "paired": {"diff": 1.0}},
        {"a": "ViPRA-FM", "b": "Scratch-FM", "variant": "held_out", "paired": {"diff": 2.0}},
    ]
    got = mod.gaps({"ViPRA-FM": col(0.45, 0.35, 0.55), "Scratch-FM": col(0.4, 0.3, 0.5)}, paired=rows)
    assert got["grid"]["paired"] == pair and got["grid"]["intervals_apart"] is False
