"""Orbax checkpoints of a TrainState: every N steps, keeping the last `max_to_keep`, restored exactly."""

from __future__ import annotations

from pathlib import Path

import jax
import orbax.checkpoint as ocp


class Checkpointer:
    def __init__(self, directory: str | Path, every: int, max_to_keep: int = 2):
        if every < 1:
            raise ValueError(f"checkpoint every: expected >= 1 steps, got {every}")
        self.every = every
        self.directory = Path(directory).absolute()
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        )

    def maybe_save(self, step: int, state, *, force: bool = False) -> bool:
        if not force and step % self.every:
            return False
        if step in self.manager.all_steps():
            return False
        self.manager.save(step, args=ocp.args.StandardSave(state))
        return True

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def restore_latest(self, like):
        """The newest checkpoint restored onto the structure, dtypes and shardings of `like`; None if none."""
        step = self.manager.latest_step()
        if step is None:
            return None
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        return self.manager.restore(step, args=ocp.args.StandardRestore(abstract))

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
