"""Parameter snapshots of a training run at chosen steps (`<section>.run.snapshot_steps`): the budget curve's input.

A snapshot is the model's whole state (`nnx.state`, parameters and buffers) at the end of optimiser step s, as the
same `.npz` the stage writes for its final weights, under `<work_dir>/snapshots/step_SSSSS/params.npz`. It is written
(atomically) before that step's checkpoint, so a run killed and resumed from any checkpoint finds every snapshot at
or below its step already on disk, and the snapshots of a resumed run are those of an uninterrupted one: writing them
reads the state and never changes it, so resume stays bit-exact.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import jax
from flax import nnx

from vipra_jax.artifacts import Artifact
from vipra_jax.config import ConfigError
from vipra_jax.train.params_io import state_to_npz
from vipra_jax.train.state import TrainState


def snapshot_name(step: int) -> str:
    """A snapshot's path inside a work directory or an artifact: `snapshots/step_01000/params.npz`."""
    return f"snapshots/step_{step:05d}/params.npz"


def weights_name(art: Artifact, step: int, key: str) -> str:
    """An artifact's final weights (`step` 0: `params.npz`) or its snapshot at `step`; refused, naming the config
    `key` that asked and the steps the artifact keeps."""
    if not step:
        return "params.npz"
    name = snapshot_name(step)
    if name not in art.files:
        have = sorted(int(f.split("/")[1][5:]) for f in art.files if f.startswith("snapshots/step_"))
        raise ConfigError(
            f"{key}: {step}, but {art.stage}/{art.id} keeps snapshots at {have or 'no step'} "
            "(its run.snapshot_steps); 0 takes its final weights"
        )
    return name


def check_snapshot_steps(snapshot_steps: Sequence[int], steps: int, section: str) -> tuple[int, ...]:
    """The steps, refused unless strictly increasing and in 1..steps-1 (the final weights are the artifact's own)."""
    s = tuple(int(v) for v in snapshot_steps)
    if any(b <= a for a, b in zip(s, s[1:], strict=False)) or any(not 1 <= v < steps for v in s):
        raise ConfigError(
            f"{section}.run.snapshot_steps: {list(s)}; expected strictly increasing steps in 1..{steps - 1} "
            f"(below {section}.run.steps={steps}: the final weights are the artifact's own)"
        )
    return s


class Snapshots:
    """Writes the snapshots of one run into `work_dir/snapshots` (`graphdef` rebuilds the model from a state)."""

    def __init__(self, work_dir: Path, steps: Sequence[int], graphdef: nnx.GraphDef):
        self.root, self.steps, self.graphdef = Path(work_dir), tuple(steps), graphdef

    def path(self, step: int) -> Path:
        return self.root / snapshot_name(step)

    def check_resumed(self, start: int) -> None:
        """A run resumed at `start` must find every snapshot at or below it (they are written before checkpoints)."""
        missing = [s for s in self.steps if s <= start and not self.path(s).exists()]
        if missing:
            raise RuntimeError(
                f"{self.path(missing[0])}: snapshot missing although the run resumes at step {start}; the work "
                "directory was changed by hand: remove it to train from scratch"
            )

    def maybe_save(self, done: int, state: TrainState) -> None:
        if done not in self.steps:
            return
        model = nnx.merge(self.graphdef, jax.device_get(state.params), jax.device_get(state.buffers))
        path = self.path(done)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(state_to_npz(nnx.state(model)))
        os.replace(tmp, path)

    def files(self) -> dict[str, Path]:
        """{`snapshot_name(s)`: its file} for every snapshot step (all written once the run has finished)."""
        return {snapshot_name(s): self.path(s) for s in self.steps}
