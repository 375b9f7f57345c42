"""One command line: `vipra` has a subcommand for every stage module of the stage registry, every evaluation and
every benchmark (vipra_jax/registry/commands.py), and each is the same command as its `python -m` form: the same
per-key help, the same one-line refusals, the same `--store`."""

import re
from pathlib import Path

import pytest

from stages import cli, latent
from vipra_jax import config as C
from vipra_jax.registry.commands import BENCHMARKS, EVALS
from vipra_jax.registry.stages import STAGES

ROOT = Path(__file__).resolve().parents[1]


def _run(capsys, fn, argv):
    try:
        rc = fn(argv)
    except SystemExit as e:
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_vipra_help_lists_every_stage_module_and_evaluation(capsys):
    rc, out, _ = _run(capsys, cli.main, ["--help"])
    assert rc == 0
    commands = cli.stage_commands()
    # every registered stage is built by one of the commands (collect builds videos and demos), pipeline builds all
    with_main = {e.module for e in STAGES} & set(commands.values())
    assert {"stages.collect", "stages.latent", "stages.tokenizer", "stages.pretrain", "stages.finetune"} <= with_main
    for name in [*commands, *(n for n, _ in EVALS), "bench", "artifacts", "ingest", "serve"]:
        assert re.search(rf"^    {name}\b", out, re.M), name
    for stage in ("videos", "demo_labels", "image_tokens", "finetune_scratch"):
        assert stage in out


def test_the_lists_hold_every_evaluation_and_benchmark_with_a_command_line():
    evals = {p.stem for p in (ROOT / "evals").glob("*.py") if "\ndef main(" in p.read_text()}
    benches = {p.stem for p in (ROOT / "benchmarks").glob("*.py") if '__name__ == "__main__"' in p.read_text()}
    assert {n for n, _ in EVALS} == evals
    assert {n for n, _ in BENCHMARKS} == benches


def test_a_stage_help_lists_its_config_keys_with_the_presets_defaults_in_both_forms(capsys):
    rc, via_vipra, _ = _run(capsys, cli.main, ["latent", "--preset", "small", "--help"])
    rc2, via_module, _ = _run(capsys, latent.main, ["--preset", "small", "--help"])
    assert rc == rc2 == 0
    # the same help, each under the name it was invoked by
    assert via_vipra.startswith("usage: vipra latent ") and via_module.startswith("usage: python -m stages.latent ")
    assert via_vipra.partition("\n\n")[2] == via_module.partition("\n\n")[2]  # after the usage lines (wrapped)
    small = C.preset("small")
    assert f"--latent.run.steps int (default {small.latent.run.steps})" in via_vipra
    assert "--latent.model.code_grid int (default 2): code_grid**2 codes per transition" in via_vipra
    assert "--data.image_size int (default " in via_vipra  # latent reads data too
    assert "--pretrain.model.depth" not in via_vipra  # ... and not pretrain's keys
    assert f"(default {C.preset('tiny').latent.run.steps})" in _run(capsys, latent.main, ["--help"])[1]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--latent.lr", "3"], "error: latent.lr: unknown key (did you mean latent.optim.lr?); latent has "),
        (["--latent.run.batch_size", "0"], "error: latent.run.batch_size: 0; expected from 1 to 65536"),
    ],
)
def test_a_bad_key_is_the_same_one_line_error_from_both_forms(capsys, tmp_path, argv, message):
    store = ["--store", str(tmp_path / "store")]
    rc, out, err = _run(capsys, cli.main, ["latent", *argv, *store])
    rc2, out2, err2 = _run(capsys, latent.main, [*argv, *store])
    assert rc == rc2 == 2 and out == out2 == ""
    assert err == err2 and len(err.strip().splitlines()) == 1 and err.startswith(message), err
    assert not (tmp_path / "store").exists()


def test_store_is_the_same_option_in_both_forms(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("VIPRA_ARTIFACTS", raising=False)
    empty = tmp_path / "store"
    empty.mkdir()
    args = ["--store", str(empty), "--input", "videos=0123abcd"]
    rc, _, err = _run(capsys, cli.main, ["latent", *args])
    rc2, _, err2 = _run(capsys, latent.main, args)
    assert rc == rc2 == 2 and err == err2 and len(err.strip().splitlines()) == 1
    assert err.startswith("error: ") and "0123abcd" in err, err
    # an empty $VIPRA_ARTIFACTS is refused the same way by the stage and by the store commands
    monkeypatch.setenv("VIPRA_ARTIFACTS", " ")
    for fn, argv in ((cli.main, ["latent"]), (latent.main, []), (cli.main, ["artifacts", "ls"])):
        rc, _, err = _run(capsys, fn, argv)
        assert rc == 2 and err.startswith("error: $VIPRA_ARTIFACTS is set but empty"), err
    rc, out, _ = _run(capsys, cli.main, ["artifacts", "--help"])
    flat = " ".join(out.split())
    assert "--store DIR artifact store root (default $VIPRA_ARTIFACTS or ./artifacts)" in flat


@pytest.mark.parametrize(
    ("command", "module_form"),
    [("pipeline", "python -m stages.pipeline"), ("policy_offline", "python -m evals.policy_offline")],
)
def test_vipra_names_itself_in_the_usage_line(capsys, command, module_form):
    rc, out, _ = _run(capsys, cli.main, [command, "--help"])
    usage = out.partition("\n\n")[0]
    assert rc == 0 and usage.startswith(f"usage: vipra {command} ") and module_form not in usage


def test_serve_eval_remote_ingest_and_pipeline_refuse_with_one_line(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("VIPRA_ARTIFACTS", raising=False)
    store = tmp_path / "store"
    store.mkdir()
    port = _free_port()
    cases = [
        (["serve", "--policy", "0123abcd", "--store", str(store)], "error: 0123abcd: no artifact id starts with"),
        (["serve", "--policy", "x", "--eval.noise", "-1"], "error: eval.noise"),
        (["eval-remote", "--server", "ws://h:1", "--clients", "0"], "error: --clients: expected >= 1, got 0"),
        (["eval-remote", "--server", "ws://h:1", "--like", "eval/0123", "--store", str(store)], "error: eval/0123"),
        (["eval-remote", "--server", f"ws://127.0.0.1:{port}"], f"error: --server ws://127.0.0.1:{port}: cannot"),
        (["ingest", "mcap", str(tmp_path / "nothing"), "--store", str(store)], "error: "),
        (["pipeline", "eval", "--latent.lr", "3"], "error: latent.lr: unknown key"),
    ]
    for argv, message in cases:
        rc, out, err = _run(capsys, cli.main, argv)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and err.startswith(message), (argv, err)
    # the evaluations take the shared --store: $VIPRA_ARTIFACTS when none is given, an empty one refused
    monkeypatch.setenv("VIPRA_ARTIFACTS", " ")
    for argv in (["policy_offline"], ["replay_demos"]):
        rc, _, err = _run(capsys, cli.main, argv)
        assert rc == 2 and "$VIPRA_ARTIFACTS is set but empty" in err and "\n" not in err.strip(), err
    monkeypatch.setenv("VIPRA_ARTIFACTS", str(store))
    rc, _, err = _run(capsys, cli.main, ["policy_offline"])
    assert rc == 2 and err.strip() == f"policy_offline: {store}: no finetune or finetune_scratch artifact", err


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
