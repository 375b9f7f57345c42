"""A real stage killed with SIGKILL at a random moment after its first checkpoint, then rerun, gives the payload of a
run that was never interrupted (the guarantee `vipra_jax/train/loop.py` states, checked on a whole build)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from vipra_jax.artifacts import Store

pytestmark = pytest.mark.slow  # reads the session's collected artifacts

# batches of 2 (tiny's are 16): the steps cost an eighth, and 100 of them outlast the 1.5 s after a checkpoint
ARGS = ["--preset", "tiny", "--seed", "0", "--tokenizer.run.batch_size", "2", "--tokenizer.run.steps", "100"]
ARGS += ["--tokenizer.runtime.checkpoint_every", "10"]


def _fresh_store(root, *artifacts):
    for a in artifacts:
        shutil.copytree(a.path, root / a.stage / a.id)
    Store(root).adopt()  # artifacts copied into a new folder: marked as a store only on request
    return root


# the tokenizer stage alone (not the tokenising of videos and demos that `python -m stages.tokenizer` goes on to):
# the training run is what a kill interrupts, and three builds of it are the test's whole cost
BUILD_TOKENIZER = "import sys; from stages.tokenizer import TOKENIZER; sys.exit(TOKENIZER.main(sys.argv[1:]))"


def _tokenizer_cmd(root):
    return [sys.executable, "-c", BUILD_TOKENIZER, *ARGS, "--store", str(root)]


def _env():
    return {**os.environ, "PYTHONPATH": os.getcwd()}


def _digests(root):
    return {
        p.parent.name: json.loads(p.read_text())["payload_digest"]
        for p in sorted(root.glob("*/*/manifest.json"))
        if p.parent.parent.name == "tokenizer"
    }


def test_a_stage_killed_after_a_checkpoint_resumes_to_the_uninterrupted_payload(collected, tmp_path):
    _, videos, demos = collected
    killed = _fresh_store(tmp_path / "killed", videos, demos)
    proc = subprocess.Popen(_tokenizer_cmd(killed), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 600
    ckpts = []
    while not ckpts:  # a finished checkpoint: Orbax renames its step directory into place when it is complete
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.monotonic() < deadline
        ckpts = [p for p in killed.glob(".work/tokenizer/*/checkpoints/*") if p.name.isdigit()]
        time.sleep(0.05)
    delay = float(np.random.default_rng().uniform(0.0, 1.5))  # anywhere in the steps, saves and logging that follow
    time.sleep(delay)
    still_running = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert still_running, f"the build finished within {delay:.2f} s of its first checkpoint: give it more steps"
    assert not _digests(killed)  # nothing was published by the killed run

    rerun = subprocess.run(_tokenizer_cmd(killed), env=_env(), capture_output=True, text=True, timeout=900)
    assert rerun.returncode == 0, f"killed {delay:.2f} s after {ckpts[0]}: " + rerun.stderr[-3000:]
    assert "resumed tokenizer " in rerun.stderr and " from step " in rerun.stderr

    straight = _fresh_store(tmp_path / "straight", videos, demos)
    clean = subprocess.run(_tokenizer_cmd(straight), env=_env(), capture_output=True, text=True, timeout=900)
    assert clean.returncode == 0, clean.stderr[-3000:]
    assert "resumed" not in clean.stderr
    assert len(_digests(straight)) == 1
    assert _digests(killed) == _digests(straight), f"killed {delay:.2f} s after {ckpts[0]}"
