"""benchmarks/lease_results.py: two workers' packs (written by gpu_run's own `pack`) into a results folder and rows."""

import gzip
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import gpu_run  # noqa: E402
import lease_results  # noqa: E402

EPISODES = "".join(
    json.dumps({"variant": "grid", "task": "stack_cube", "episode": e, "repeat": 0, "success": float(e % 2)}) + "\n"
    for e in range(4)
)


def _artifact(store: Path, stage: str, id_: str, manifest: dict, **files: str) -> None:
    d = store / stage / id_
    d.mkdir(parents=True)
    (d / "manifest.json").write_text(json.dumps({"stage": stage, "id": id_, **manifest}))
    for name, text in files.items():
        (d / name.replace("__", ".")).write_text(text)


def _store(root: Path) -> Path:
    store = root / "store"
    policy = {
        "seed": 0,
        "created": "2026-12-25T09:17:13+00:00",
        # augmentation keys as a manifest from before `augment_style` has them: the style reads as its default
        "config": {
            "finetune": {
                "optim": {"lr": 3e-4},
                "run": {"steps": 6000},
                "visuomotor": {},
                "augment": True,
                "augment_frames": "together",
            }
        },
        "metrics": {"init": "pretrained", "train_seed": 2, "val/action_mse": 0.174},
        "inputs": {},
    }
    _artifact(store, "finetune", "p1", policy, eval__json='{"validation": {"action_mse": 0.174}}')
    summary = {
        "table": {"grid": {"average": {"success": {"rate": 0.273, "lo": 0.22, "hi": 0.33}}}},
        "headline": None,
        "policy": {"init": "pretrained", "head": "fm", "artifact": "finetune/p1"},
        "expert_agreement": {"grid": {"average": {"expert_pos_error": 0.024, "expert_gripper_agreement": 0.78}}},
    }
    ev = {
        "seed": 0,
        "created": "2026-12-25T09:20:34+00:00",
        "git_commit": "8727d6a8e0",
        "host": {"device": "gpu:NVIDIA H200"},
        "config": {"eval": {"execute_steps": 7, "noise": 1.0, "flow_steps": 0, "snapshot_step": 0}},
        "inputs": {"policy": "p1"},
        "metrics": {"episodes": 4, "funnel/reach": 0.5, "funnel/grasp": 0.4, "funnel/lift": 0.3, "funnel/carry": 0.2},
    }
    _artifact(
        store, "eval", "e1", ev, summary__json=json.dumps(summary), table__md="| AVG |\n", episodes__jsonl=EPISODES
    )
    return store


def _pack(root: Path, worker: str, store: Path, steps: str) -> Path:
    run = root / f"run_{worker}"
    (run / "results").mkdir(parents=True)
    (run / "steps.log").write_text(steps)
    (run / "results" / "bench.jsonl").write_text('{"bench": "x"}\n')
    out = root / "out" / worker
    gpu_run.pack(run, out, store, 16 << 20, 2)
    return out


def test_two_workers_packs_become_one_results_folder_and_one_row(tmp_path, capsys):
    store = _store(tmp_path)
    a = _pack(tmp_path, "check", store, "start vipra_fm\n")
    b = _pack(tmp_path, "scratch", store, "start scratch_fm\n")
    into, rows = tmp_path / "results" / "gpu_x", tmp_path / "rows.jsonl"
    argv = [str(a), str(b / "results_00.tar.gz"), "--into", str(into), "--lease", "lease12", "--rows", str(rows)]
    assert lease_results.main([*argv, "--preset", "small"]) == 0
    names = sorted(p.relative_to(into).as_posix() for p in into.rglob("*") if p.is_file())
    assert names == [
        "eval_e1.episodes.jsonl.gz",
        "eval_e1.manifest.json",
        "eval_e1.summary.json",
        "eval_e1.table.md",
        "finetune_p1.eval.json",
        "finetune_p1.manifest.json",
        "lease12_check.steps.log",
        "lease12_check/bench.jsonl",
        "lease12_check_stage_times.json",
        "lease12_scratch.steps.log",
        "lease12_scratch/bench.jsonl",
        "lease12_scratch_stage_times.json",
    ]
    gz = (into / "eval_e1.episodes.jsonl.gz").read_bytes()
    assert gzip.decompress(gz).decode() == EPISODES and gz[4:8] == b"\0\0\0\0"  # no timestamp: the same bytes again
    assert (into / "lease12_scratch.steps.log").read_text() == "start scratch_fm\n"
    (row,) = [json.loads(line) for line in rows.read_text().splitlines()]
    assert row == {
        "bench": "closed_loop",
        "device": "NVIDIA H200",
        "date": "2026-12-25",
        "commit": "8727d6a",
        "seed": 0,
        "eval": "eval/e1",
        "policy": "finetune/p1",
        "role": "vipra_fm",
        "preset": "small",
        "snapshot_step": 0,
        "execute_steps": 7,
        "noise": 1.0,
        "flow_steps": 0,
        "lr": 3e-4,
        "train_seed": 2,
        "init": "pretrained",
        "train_steps": 6000,
        "augment_frames": "together",
        "augment_style": "official",
        "augment_tokens": True,
        "augment": True,
        "val_action_mse": 0.174,
        "grid": 0.273,
        "grid_lo": 0.22,
        "grid_hi": 0.33,
        "headline": None,
        "funnel_reach": 0.5,
        "funnel_grasp": 0.4,
        "funnel_lift": 0.3,
        "funnel_carry": 0.2,
        "expert_pos_error": 0.024,
        "expert_gripper_agreement": 0.78,
        "episodes": 4,
    }
    # again: nothing new, nothing appended
    assert lease_results.main([*argv, "--preset", "small"]) == 0
    assert "0 files written, 12 already there" in capsys.readouterr().out and len(rows.read_text().splitlines()) == 1
    # a file changed in the results folder is never overwritten, and nothing else is written either
    (into / "eval_e1.table.md").write_text("edited by hand\n")
    (into / "finetune_p1.eval.json").unlink()
    with pytest.raises(SystemExit, match=r"eval_e1.table.md exists with other content; not overwritten"):
        lease_results.main(argv[:-2])
    assert not (into / "finetune_p1.eval.json").exists()


def test_bad_inputs_are_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "bad.tar.gz").write_bytes(b"not a tarball")
    (tmp_path / "notes.txt").write_text("x")
    for argv, message in [
        ([str(tmp_path / "empty")], "empty: no results_*.tar.gz in this folder"),
        ([str(tmp_path / "bad.tar.gz")], "bad.tar.gz: not a readable .tar.gz"),
        ([str(tmp_path / "notes.txt")], "notes.txt: expected a results_*.tar.gz archive or a folder of them"),
        ([str(tmp_path / "empty"), "--rows", "r.jsonl"], "--rows needs --preset"),
    ]:
        with pytest.raises(SystemExit) as e:
            lease_results.main([*argv, "--into", str(tmp_path / "into"), "--lease", "l"])
        assert message in str(e.value) and "\n" not in str(e.value)
    store = _store(tmp_path / "s")
    pack = _pack(tmp_path, "w", store, "")
    (tmp_path / "rows.jsonl").write_text('{"eval": "eval/old"}\n{broken\n')
    with pytest.raises(SystemExit, match=r"rows.jsonl:2: not a JSON line"):
        lease_results.main(
            [
                str(pack),
                "--into",
                str(tmp_path / "i"),
                "--lease",
                "l",
                "--rows",
                str(tmp_path / "rows.jsonl"),
                "--preset",
                "small",
            ]
        )


@pytest.mark.parametrize(
    "block, proprio, role",
    [
        ({"init": "pretrained", "head": "ar"}, False, "vipra_ar"),
        ({"init": "scratch", "head": "fm"}, False, "scratch_fm"),
        ({"init": "visuomotor", "head": "fm"}, False, "baseline_fm"),
        ({"init": "visuomotor", "head": "fm"}, True, "baseline_fm_proprio"),
    ],
)
def test_the_role_of_each_policy_kind(block, proprio, role):
    from stages.pipeline import REPORT_VARIANTS

    assert lease_results._role(block, proprio) == role and role in REPORT_VARIANTS
