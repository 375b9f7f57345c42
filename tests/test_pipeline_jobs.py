"""`pipeline report/demo --jobs N`: the policies' chains built in N processes at once into one store, then the
report from what they built (one GPU runs the `small` demo's three chains inside one lease this way)."""

import sys
import time

import pytest

from stages import evaluate, pipeline
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import ArtifactError
from vipra_jax.config import ConfigError


def _py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def test_commands_run_jobs_at_a_time_with_their_output_prefixed():
    lines = []
    nap = "import time, sys; print('start', flush=True); time.sleep(1.0); print('done')"
    t0 = time.perf_counter()
    assert pipeline.run_parallel({"a": _py(nap), "b": _py(nap)}, 2, {"PATH": ""}, lines.append) == []
    together = time.perf_counter() - t0
    assert sorted(lines) == ["[a] done", "[a] start", "[b] done", "[b] start"]
    lines.clear()
    t0 = time.perf_counter()
    assert pipeline.run_parallel({"a": _py(nap), "b": _py(nap)}, 1, {"PATH": ""}, lines.append) == []
    one_by_one = time.perf_counter() - t0
    assert lines == ["[a] start", "[a] done", "[b] start", "[b] done"]  # in order, one at a time
    assert together < 1.8 < 2.0 <= one_by_one


def test_a_failing_command_is_named_with_its_status_and_last_lines_and_the_others_still_run():
    lines = []
    bad = "import sys; [print(f'line {i}') for i in range(8)]; sys.exit(3)"
    failed = pipeline.run_parallel({"bad": _py(bad), "ok": _py("print('fine')")}, 1, {}, lines.append)
    assert failed == ["bad: exit 3; last lines: line 3 | line 4 | line 5 | line 6 | line 7"]
    assert "[ok] fine" in lines
    with pytest.raises(ConfigError, match=r"--jobs: 0; expected 1 or more"):
        pipeline.run_parallel({"a": _py("pass")}, 0, {}, lines.append)


def test_each_report_variant_on_the_command_line_is_the_variant_the_report_builds():
    base = C.preset("tiny")
    for role, keys in pipeline.REPORT_VARIANTS.items():
        cfg, rest = C.parse_args(["--preset", "tiny", *pipeline.variant_args(keys)])
        assert rest == [] and cfg == pipeline.variant(base, keys), role
    assert pipeline.variant_args({"finetune.visuomotor.proprio": True}) == ["--finetune.visuomotor.proprio", "true"]


def test_the_children_get_the_config_overrides_seed_store_and_a_share_of_the_gpu(tmp_path, monkeypatch):
    seen = {}

    def fake(commands, jobs, env, log):
        seen.update(commands=commands, jobs=jobs, env=env)
        return ["vipra_fm: exit 1; last lines: boom"]

    monkeypatch.setattr(pipeline, "run_parallel", fake)
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    from vipra_jax.artifacts import Store

    store = Store(tmp_path / "s")
    argv = ["demo", "--preset", "small", "--seed", "3", "--store", "x", "--jobs", "3", "--eval.noise", "0"]
    with pytest.raises(ArtifactError, match=r"a chain failed: vipra_fm: exit 1; last lines: boom"):
        pipeline.build_evals_in_parallel(argv, pipeline.DEMO_ROLES, 3, store, 3, log=lambda s: None)
    assert list(seen["commands"]) == list(pipeline.DEMO_ROLES) and seen["jobs"] == 3
    scratch = seen["commands"]["scratch_fm"]
    assert scratch[1:4] == ["-m", "stages.pipeline", "eval"]
    assert scratch[4:] == [
        "--preset", "small", "--eval.noise", "0", "--finetune.model.head", "fm", "--finetune.init", "scratch",
        "--seed", "3", "--store", str(store.root),
    ]  # fmt: skip
    assert seen["env"]["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.30"
    monkeypatch.setenv("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.2")  # the user's own share wins
    with pytest.raises(ArtifactError):
        pipeline.build_evals_in_parallel(argv, ("vipra_fm",), 3, store, 3, log=lambda s: None)
    assert seen["env"]["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.2"
    with pytest.raises(ConfigError, match=r"report --roles: \['nope'\]"):
        pipeline.build_evals_in_parallel(argv, ("nope",), 3, store, 3, log=lambda s: None)


@pytest.mark.slow
def test_report_with_jobs_builds_the_chain_in_a_child_and_reports_what_it_built(evaluated, capsys):
    store, art = evaluated
    argv = ["report", "--preset", "tiny", "--store", str(store.root), "--roles", "vipra_fm", "--jobs", "2"]
    assert pipeline.main(argv) == 0
    err = capsys.readouterr().err
    assert f"[vipra_fm] [eval] cache hit {art.id}" in err  # the child found the evaluation the fixture built
    assert "[pipeline] 1 chains, 2 at a time" in err
    same = build(evaluate.REPORT, C.preset("tiny"), 0, store, {"vipra_fm": art})
    assert store.latest("report").id == same.id and same.inputs == {"vipra_fm": art.id}
