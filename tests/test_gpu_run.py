"""benchmarks/gpu_run.py: the unattended GPU programme's runner, with stub steps on the CPU."""

import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import gpu_run  # noqa: E402


def _plan(tmp_path: Path, steps, env=None) -> Path:
    path = tmp_path / "plan.json"
    path.write_text(json.dumps({"env": env or {}, "steps": steps}))
    return path


def _cli(*args, timeout=60):
    return subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "gpu_run.py"), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def _wait_finished(run_dir: Path, seconds=30):
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        if gpu_run.finished(run_dir):
            return
        time.sleep(0.1)
    raise AssertionError(f"the worker did not finish in {seconds}s: {(run_dir / 'steps.log').read_text()}")


def test_steps_run_detached_in_order_a_failure_and_a_timeout_do_not_stop_the_next(tmp_path):
    plan = _plan(
        tmp_path,
        [
            {"name": "env", "cmd": "echo $GREETING > $RESULTS/env.jsonl"},
            {"name": "fails", "cmd": "echo about to fail; exit 3"},
            {"name": "slow", "cmd": "sleep 1.5; echo slow done"},
            {"name": "hangs", "cmd": "sleep 60", "timeout": 1},
            {"name": "last", "cmd": "echo $RUN_DIR"},
        ],
        env={"GREETING": "hi-from-$USER_FOR_TEST"},
    )
    run = tmp_path / "run"
    t0 = time.monotonic()
    env = {**os.environ, "USER_FOR_TEST": "tester"}
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "gpu_run.py"), "start", str(run), "--plan", str(plan)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=30,
    )
    assert out.returncode == 0, out.stderr
    assert time.monotonic() - t0 < 1.4  # start returns before the 1.5 s step could have ended
    assert not gpu_run.finished(run)
    _wait_finished(run)
    res = gpu_run.step_results(run)
    assert {k: v["rc"] for k, v in res.items()} == {"env": 0, "fails": 3, "slow": 0, "hangs": 124, "last": 0}
    assert 0.9 < res["hangs"]["seconds"] < 10
    assert (run / "results" / "env.jsonl").read_text() == "hi-from-tester\n"
    assert "about to fail" in (run / "logs" / "fails.log").read_text()
    assert "killed after its time limit" in (run / "logs" / "hangs.log").read_text()
    assert (run / "logs" / "last.log").read_text().strip().endswith(str(run.resolve()))
    events = [line.split()[1] for line in (run / "steps.log").read_text().splitlines()]
    assert events == ["launch", "begin"] + ["start", "end"] * 5 + ["finish"]
    assert _cli("status", run).returncode == 0  # finished


def test_a_rerun_skips_the_steps_that_succeeded_and_retries_the_rest(tmp_path):
    marker = tmp_path / "count"
    plan = _plan(
        tmp_path,
        [
            {"name": "once", "cmd": f"echo x >> {marker}"},
            {"name": "flaky", "cmd": f"test $(wc -l < {marker}) -ge 2 || {{ echo y >> {marker}; exit 1; }}"},
        ],
    )
    run = tmp_path / "run"
    gpu_run.start(run, str(plan))
    _wait_finished(run)
    assert gpu_run.step_results(run)["flaky"]["state"] == "failed"
    gpu_run.start(run, str(plan))
    _wait_finished(run)
    res = gpu_run.step_results(run)
    assert res["once"]["state"] == "done" and res["flaky"]["state"] == "done"
    assert marker.read_text() == "x\ny\n"  # `once` ran a single time
    assert "skip once reason=done-earlier" in (run / "steps.log").read_text()
    gpu_run.start(run, str(plan), redo=["once"])
    _wait_finished(run)
    assert marker.read_text().count("x") == 2


def test_the_worker_survives_the_terminal_that_started_it(tmp_path):
    plan = _plan(tmp_path, [{"name": "outlives", "cmd": "sleep 2; echo survived > $RESULTS/ok"}])
    run = tmp_path / "run"
    # a "terminal": a shell in its own session that starts the run, then the whole session is killed
    shell = subprocess.Popen(
        ["bash", "-c", f"{sys.executable} {ROOT / 'benchmarks' / 'gpu_run.py'} start {run} --plan {plan}; sleep 30"],
        cwd=ROOT,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    t_end = time.monotonic() + 20
    while not (run / "worker.pid").exists() and time.monotonic() < t_end:
        time.sleep(0.05)
    time.sleep(0.3)
    os.killpg(shell.pid, signal.SIGHUP)
    os.killpg(shell.pid, signal.SIGKILL)
    shell.wait()
    _wait_finished(run)
    assert (run / "results" / "ok").read_text() == "survived\n"


def test_a_second_start_while_the_worker_runs_is_refused(tmp_path):
    plan = _plan(tmp_path, [{"name": "long", "cmd": "sleep 2"}])
    run = tmp_path / "run"
    gpu_run.start(run, str(plan))
    out = _cli("start", run, "--plan", plan)
    assert out.returncode == 2 and "still running" in out.stderr and str(run) in out.stderr
    _wait_finished(run)


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not JSON"),
        ('{"steps": []}', "non-empty 'steps'"),
        ('{"steps": [{"name": "a"}]}', "string 'name' and 'cmd'"),
        ('{"steps": [{"name": "a", "cmd": "x"}, {"name": "a", "cmd": "y"}]}', "must be unique"),
        ('{"steps": [{"name": "a", "cmd": "x", "timeout": -1}]}', "timeout must be a positive"),
    ],
)
def test_bad_plans_get_one_line_naming_the_file(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    out = _cli("start", tmp_path / "run", "--plan", path)
    assert out.returncode == 2
    assert message in out.stderr and "bad.json" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run" / "worker.pid").exists()


def test_unknown_step_names_and_missing_run_dirs_are_refused(tmp_path):
    plan = _plan(tmp_path, [{"name": "a", "cmd": "true"}])
    out = _cli("start", tmp_path / "run", "--plan", plan, "--only", "b")
    assert out.returncode == 2 and "--only b" in out.stderr
    out = _cli("wait", tmp_path / "nowhere", "--seconds", "1")
    assert out.returncode == 2 and "not a run directory" in out.stderr


def test_wait_reports_progress_and_returns_3_while_running(tmp_path):
    plan = _plan(tmp_path, [{"name": "tick", "cmd": "echo working; sleep 3"}])
    run = tmp_path / "run"
    gpu_run.start(run, str(plan))
    out = _cli("wait", run, "--seconds", "1", "--poll", "0.2")
    assert out.returncode == 3
    assert "tick" in out.stdout and "running" in out.stdout
    out = _cli("wait", run, "--seconds", "20", "--poll", "0.2")
    assert out.returncode == 0 and "finished" in out.stdout


def _fake_store(root: Path) -> None:
    for stage, aid, secs, files in (
        ("latent", "aaaa", 12.5, {"codes.json": b'{"perplexity": 5.1}', "params.npz": b"\0" * 5000}),
        ("eval", "bbbb", 30.0, {"summary.json": b"{}", "montage.mp4": os.urandom(300_000)}),
    ):
        d = root / stage / aid
        d.mkdir(parents=True)
        manifest = {"stage": stage, "id": aid, "created": f"2026-12-15T00:00:{secs:04.1f}Z"}
        manifest["metrics"] = {"build_seconds": secs, "loss": 0.5, "nested": {"x": 1}}
        (d / "manifest.json").write_text(json.dumps(manifest))
        for name, data in files.items():
            (d / name).write_bytes(data)


def test_pack_fills_archives_within_the_limits_and_lists_what_it_left_out(tmp_path):
    cmd = "head -c 150000 /dev/urandom > $RESULTS/rows.jsonl; head -c 150000 /dev/urandom > $RESULTS/more.jsonl"
    plan = _plan(tmp_path, [{"name": "big", "cmd": cmd}])
    run = tmp_path / "run"
    gpu_run.start(run, str(plan))
    _wait_finished(run)
    store = tmp_path / "store"
    _fake_store(store)
    limit = 256 << 10  # 256 KiB archives: the 300 kB montage cannot fit, the two 150 kB rows need one each
    paths = gpu_run.pack(run, tmp_path / "out", store, max_bytes=limit, max_files=3)
    assert len(paths) == 2 and all(p.stat().st_size <= limit for p in paths)
    members = {}
    for p in paths:
        with tarfile.open(p) as tar:
            for m in tar.getmembers():
                members[m.name] = tar.extractfile(m).read()
    assert members["steps.log"] == (run / "steps.log").read_bytes()
    assert members["results/rows.jsonl"] == (run / "results" / "rows.jsonl").read_bytes()
    assert members["store/latent/aaaa/codes.json"] == b'{"perplexity": 5.1}'
    assert "store/latent/aaaa/params.npz" not in members  # weights are not results
    assert "store/eval/bbbb/montage.mp4" not in members
    assert "montage.mp4" in members["LEFT_OUT.txt"].decode()
    times = json.loads(members["stage_times.json"])
    assert [(r["stage"], r["build_seconds"]) for r in times] == [("latent", 12.5), ("eval", 30.0)]
    assert times[0]["metrics"] == {"build_seconds": 12.5, "loss": 0.5}
    # with one archive only, what does not fit is left out and named, never an archive over the limit
    one = gpu_run.pack(run, tmp_path / "out1", store, max_bytes=limit, max_files=1)
    assert len(one) == 1 and one[0].stat().st_size <= limit
    with tarfile.open(one[0]) as tar:
        left = tar.extractfile("LEFT_OUT.txt").read().decode()
    assert "no archive left" in left


def test_the_builtin_gpu_plan_is_valid_and_puts_the_chain_first():
    plan = gpu_run.load_plan("gpu")
    names = [s["name"] for s in plan["steps"]]
    assert names[0] == "demo" and names.index("demo") < names.index("latency_small")
    (demo,) = (s["cmd"] for s in plan["steps"] if s["name"] == "demo")
    assert "stages.pipeline demo --preset small" in demo and demo.endswith("--jobs 3")
    assert "--finetune.visuomotor.text_encoder bpe" in demo  # the baseline's text, too, without MiniLM's weights


PIPELINE_FLAGS = {"--store", "--seed", "--roles", "--out", "--repro-dir", "--lock-timeout", "--jobs"}


def _pipeline_args(cmd: str) -> list[list[str]]:
    """The arguments after `python -m stages.pipeline COMMAND` of every such command in a step's shell line."""
    import shlex

    words = shlex.split(cmd.replace("&&", " && "))
    out, i = [], 0
    while i < len(words):
        if words[i : i + 3] == ["python", "-m", "stages.pipeline"]:
            j = i + 4
            while j < len(words) and words[j] not in ("&&", ";", "|"):
                j += 1
            out.append(words[i + 4 : j])
            i = j
        else:
            i += 1
    return out


@pytest.mark.parametrize("path", sorted((ROOT / "benchmarks" / "gpu_plans").glob("*.json")), ids=lambda p: p.stem)
def test_every_committed_plan_loads_and_its_pipeline_configs_parse(path):
    from vipra_jax import config as config_lib

    plan = gpu_run.load_plan(str(path))
    parsed = 0
    for step in plan["steps"]:
        for args in _pipeline_args(step["cmd"]):
            cfg, rest = config_lib.parse_args(args)  # an unknown key or a wrong type raises, naming the key
            flags = {a.split("=")[0] for a in rest if a.startswith("--")}
            assert flags <= PIPELINE_FLAGS, f"{path.name} {step['name']}: unknown flags {flags - PIPELINE_FLAGS}"
            assert cfg.preset in ("tiny", "cpu", "small", "paper")
            parsed += 1
    assert parsed or not any("stages.pipeline" in s["cmd"] for s in plan["steps"])
    # gpu_run.sh puts the carried wheels (/tmp/site) and the checkout on PYTHONPATH; a plan may add to it, not drop it
    env = gpu_run._expand_env(plan["env"], {"PYTHONPATH": "/tmp/site:/repo", "PATH": os.environ["PATH"]})
    assert env["PYTHONPATH"].split(":")[-2:] == ["/tmp/site", "/repo"], f"{path.name}: PYTHONPATH {env['PYTHONPATH']}"


def test_the_plan_check_catches_a_mistyped_key(tmp_path):
    from vipra_jax import config as config_lib
    from vipra_jax.config import ConfigError

    path = _plan(tmp_path, [{"name": "a", "cmd": "python -m stages.pipeline eval --preset small --finetune.lr 3e-4"}])
    (args,) = _pipeline_args(gpu_run.load_plan(str(path))["steps"][0]["cmd"])
    with pytest.raises(ConfigError, match="finetune.lr"):
        config_lib.parse_args(args)
