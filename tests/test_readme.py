"""The README's commands work as written after `make setup`: the programs they name exist (`.venv/bin/...`, make
targets), and the cheap ones run (`make help`, `--help` of every `vipra` command, `--print-config` of a stage,
the PRESET check, `make clean`'s notes)."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FENCE = re.compile(r"^```bash\n(.*?)^```", re.M | re.S)
ANY_FENCE = re.compile(r"^```.*?^```", re.M | re.S)
PROGRAMS = ("make ", ".venv/bin/", "vipra ", "python ", "python3 ")


def readme_commands() -> list[str]:
    """Every shell command of the README: the lines of its bash blocks (comments cut) and code spans that start
    with a program."""
    text = README.read_text()
    cmds = []
    for block in FENCE.findall(text):
        for line in block.splitlines():
            line = re.split(r"\s+#", line, maxsplit=1)[0].strip()
            if line and not line.startswith("#"):
                cmds.append(line)
    spans = re.findall(r"`([^`]+)`", ANY_FENCE.sub("", text).replace("\n", " "))
    return cmds + [s for s in spans if s.startswith(PROGRAMS)]


def make_targets() -> dict[str, str]:
    """Makefile targets with a `##` description: name -> description."""
    text = (ROOT / "Makefile").read_text()
    return dict(re.findall(r"^([a-z][a-z-]*):[^\n#]*## (.*)$", text, re.M))


def _venv(name: str) -> list[str]:
    """`.venv/bin/<name>` as written where `make setup` made it, else this interpreter's equivalent."""
    path = ROOT / ".venv" / "bin" / name
    if path.exists():
        return [str(path)]
    return [sys.executable] if name == "python" else [sys.executable, "-m", "stages.cli"]


def _env(**extra: str) -> dict[str, str]:
    """This environment as a user's shell has it: without the variables of a make that runs the suite (`make
    test`), which would turn a `make` started here into a sub-make (`make[1]: ...`)."""
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS", "MAKEFILES")}
    return {**env, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]), **extra}


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    env = _env()
    return subprocess.run(cmd, cwd=kw.pop("cwd", ROOT), env=env, capture_output=True, text=True, timeout=180, **kw)


def test_the_readme_names_its_commands_by_the_paths_setup_makes():
    cmds = readme_commands()
    assert len(cmds) >= 20 and any(c.startswith(".venv/bin/vipra ") for c in cmds)
    bare = [c for c in cmds if c.startswith(("vipra ", "python ", "python3 "))]
    assert bare == [], f"not on the PATH after `make setup` (write .venv/bin/...): {bare}"
    if (ROOT / ".venv").exists():  # after make setup: the programs are there
        for prog in {c.split()[0] for c in cmds if c.startswith(".venv/bin/")}:
            assert (ROOT / prog).exists(), prog


def test_every_make_command_in_the_readme_is_a_target_and_every_target_is_in_its_table():
    targets = make_targets()
    named = {c.split()[1] for c in readme_commands() if c.startswith("make ") and len(c.split()) > 1}
    assert named - set(targets) == set(), "README runs make targets the Makefile lacks"
    table = set(re.findall(r"^\| `make ([a-z-]+)`", README.read_text(), re.M))
    assert set(targets) - table == set(), "targets missing from the README's table"


def test_make_help_is_the_default_goal_and_lists_every_target():
    out = _run(["make", "-s"])
    assert out.returncode == 0, out.stderr
    listed = dict(re.findall(r"^  ([a-z][a-z-]*)\s+(.+)$", out.stdout, re.M))
    assert listed == make_targets()
    assert _run(["make", "-s", "help"]).stdout == out.stdout


def test_make_refuses_an_unknown_preset_with_one_line_and_the_closest_name():
    out = _run(["make", "-s", "demo", "PRESET=tiyn", f"PY={sys.executable}"])
    assert out.returncode != 0
    lines = [line for line in out.stderr.splitlines() if not line.startswith("make:") or "PRESET" in line]
    assert lines == ["make: PRESET=tiyn is not a preset (did you mean tiny?); expected one of cpu, paper, small, tiny"]
    assert _run(["make", "-s", "preset-check", "PRESET=small", f"PY={sys.executable}"]).returncode == 0
    dry = _run(["make", "-n", "demo", "PRESET=small"]).stdout  # the demo runs the preset it is given
    assert "-m stages.pipeline demo --preset small " in dry


def test_every_vipra_command_in_the_readme_parses(capsys):
    seen = set()
    for cmd in readme_commands():
        if not cmd.startswith(".venv/bin/vipra "):
            continue
        words = shlex.split(cmd.replace("[", " ").replace("]", " "))[1:]
        sub = []
        for w in words[:2]:
            if not re.fullmatch(r"[a-z][a-z-]*", w):
                break
            sub.append(w)
        seen.add(tuple(sub))
    assert {("artifacts", "ls"), ("serve",), ("export", "lerobot"), ("ingest", "lerobot")} <= seen
    out = _run([*_venv("vipra"), "--help"])  # the program itself, once
    assert out.returncode == 0 and "usage: vipra" in out.stdout, out.stderr[-500:]
    from stages import cli

    for sub in sorted(seen - {()}):  # each subcommand's parser, in this process (one import of JAX, not ten)
        with pytest.raises(SystemExit) as stop:
            cli.main([*sub, "--help"])
        assert stop.value.code == 0, sub
        assert "usage:" in capsys.readouterr().out, sub


def test_the_stage_command_line_prints_the_config_it_would_hash():
    (line,) = [c for c in readme_commands() if c.startswith(".venv/bin/python -m stages.<stage>")]
    assert "--preset tiny --seed 0" in line
    out = _run([*_venv("python"), "-m", "stages.collect", "--preset", "tiny", "--seed", "0", "--print-config"])
    assert out.returncode == 0, out.stderr[-500:]
    assert "Failed to import warp" not in out.stdout + out.stderr  # vipra_jax/warp_notice.py
    cfg = json.loads(out.stdout)
    assert cfg["videos"]["data"]["image_size"] == 64


def test_the_report_page_command_in_the_readme_runs():
    (line,) = [c for c in readme_commands() if c.startswith(".venv/bin/python -m evals.report_html")]
    out = _run([*_venv("python"), "-m", "evals.report_html", "--help"])
    assert out.returncode == 0 and "report.html" in out.stdout, out.stderr[-500:]


def test_make_clean_names_the_caches_it_leaves(tmp_path):
    work = tmp_path / "checkout"
    (work / "artifacts").mkdir(parents=True)
    (work / "artifacts" / "README.md").write_text("kept")
    (work / "artifacts" / "eval").mkdir()
    (work / ".xla_cache").mkdir()
    lpips, xla = tmp_path / "lpips", tmp_path / "shared_xla"
    lpips.mkdir()
    xla.mkdir()
    args = ["make", "-s", "-f", str(ROOT / "Makefile"), "clean", f"VIPRA_CACHE={lpips}"]
    env = _env(JAX_COMPILATION_CACHE_DIR=str(xla))
    out = subprocess.run(args, cwd=work, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert (
        sorted(p.name for p in (work / "artifacts").iterdir()) == ["README.md"] and not (work / ".xla_cache").exists()
    )
    assert lpips.exists() and xla.exists()  # outside the checkout: named, not removed
    assert f"clean: left JAX's compile cache {xla}" in out.stdout
    assert f"clean: left the LPIPS and MiniLM weights in {lpips}" in out.stdout
    inside = {**env, "JAX_COMPILATION_CACHE_DIR": str(work / ".xla_cache")}
    out = subprocess.run(args, cwd=work, env=inside, capture_output=True, text=True, timeout=60)
    assert "compile cache" not in out.stdout  # the checkout's own cache is simply emptied


def test_the_demo_target_defaults_to_the_tiny_preset():
    assert "-m stages.pipeline demo --preset tiny " in _run(["make", "-n", "demo"]).stdout
