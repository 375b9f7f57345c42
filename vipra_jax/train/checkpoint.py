"""Orbax checkpoints of a TrainState: every N steps, keeping the last `max_to_keep`, restored exactly.

Each finished checkpoint is hashed (`checkpoint_digests.json` beside the Orbax directory), and a resume checks the
hash first: a checkpoint whose bytes changed is discarded with a message and the run resumes from the previous
good one (or starts over), so a damaged checkpoint can never put other weights under the same artifact id.
Saves stay asynchronous: a checkpoint is hashed once Orbax has finished it (at the next save, or at close).

A save that fails because the disk is full makes Orbax's background threads log the same error with a traceback
from each of them; those records are dropped (`DiskFullNoise`), since the failure itself reaches the build, which
reports it as one line (`vipra_jax/artifacts.py`, `disk_full_path`). Every other Orbax record is kept.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import sys
from pathlib import Path

import jax
import orbax.checkpoint as ocp

DIGESTS = "checkpoint_digests.json"
_DISK_FULL = ("No space left on device", "os_error_code='28'")


class DiskFullNoise(logging.Filter):
    """Drops the log records (with their tracebacks) that Orbax's threads write for a save the disk had no room for."""

    def filter(self, record: logging.LogRecord) -> bool:
        texts = [record.getMessage()]
        err = record.exc_info[1] if record.exc_info else None
        while err is not None:
            texts.append(str(err))
            err = err.__cause__ or err.__context__
        return not any(m in t for t in texts for m in _DISK_FULL)


_NOISE = DiskFullNoise()


def tree_digest(root: Path) -> str:
    """sha256 over the sorted (relative path, file sha256) pairs under `root`."""
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        fh = hashlib.sha256()
        with open(p, "rb") as f:
            while block := f.read(1 << 20):
                fh.update(block)
        h.update(f"{p.relative_to(root).as_posix()}\0{fh.hexdigest()}\n".encode())
    return h.hexdigest()


class Checkpointer:
    def __init__(self, directory: str | Path, every: int, max_to_keep: int = 2):
        if every < 1:
            raise ValueError(f"checkpoint every: expected >= 1 steps, got {every}")
        self.every = every
        if _NOISE not in logging.getLogger("absl").filters:  # Orbax logs through absl's logger
            logging.getLogger("absl").addFilter(_NOISE)
        self.directory = Path(directory).absolute()
        self.digests_path = self.directory.parent / f"{self.directory.name}_{DIGESTS}"
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        )

    # ---------------------------------------------------------------- digests
    def _digests(self) -> dict[str, str]:
        try:
            d = json.loads(self.digests_path.read_text())
            return d if isinstance(d, dict) else {}
        except (FileNotFoundError, json.JSONDecodeError):  # none yet, or torn by a kill: rehashed below
            return {}

    def _step_dir(self, step: int) -> Path:
        return self.directory / str(step)

    def _record_finished(self) -> None:
        """Hash every checkpoint without a digest once Orbax has finished writing it (a save is due only every
        N steps, so the previous one is long done: the wait returns at once); forget deleted ones."""
        self.manager.wait_until_finished()
        old = self._digests()
        new = {str(s): old.get(str(s)) or tree_digest(self._step_dir(s)) for s in self.manager.all_steps()}
        if new != old:
            tmp = self.digests_path.with_suffix(".tmp")
            tmp.write_text(json.dumps(new, sort_keys=True))
            os.replace(tmp, self.digests_path)

    # ---------------------------------------------------------------- saving
    def maybe_save(self, step: int, state, *, force: bool = False) -> bool:
        if not force and step % self.every:
            return False
        if step in self.manager.all_steps():
            return False
        self._record_finished()
        self.manager.save(step, args=ocp.args.StandardSave(state))
        return True

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    # ---------------------------------------------------------------- restoring
    def restore_latest(self, like):
        """The newest checkpoint whose bytes match its digest, restored onto the structure, dtypes and shardings of
        `like`; None if there is none. A checkpoint that does not match is deleted, with a message."""
        digests = self._digests()
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        for step in sorted(self.manager.all_steps(), reverse=True):
            want = digests.get(str(step))
            if want is not None and tree_digest(self._step_dir(step)) != want:
                print(
                    f"checkpoint {self._step_dir(step)}: its bytes changed since it was saved (sha256 differs from "
                    f"{self.digests_path.name}); discarding it",
                    file=sys.stderr,
                )
                self.manager.delete(step)
                continue
            if want is None:  # finished, but the run died before hashing it: Orbax commits atomically
                print(
                    f"checkpoint {self._step_dir(step)}: no digest recorded (resuming from it unverified)",
                    file=sys.stderr,
                )
            return self.manager.restore(step, args=ocp.args.StandardRestore(abstract))
        return None

    def close(self) -> None:
        self.manager.wait_until_finished()
        self._record_finished()
        self.manager.close()
