"""The training loop: resume from the newest checkpoint, step, log, checkpoint, with a progress bar.

Exact resume: the batch of step k is a pure function of k (`batch_fn`), and the PRNG key rides in the train state,
so a run killed after checkpoint k and restarted reproduces the uninterrupted run bit for bit (on CPU).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

import jax
from tqdm import tqdm

from vipra_jax.train.checkpoint import Checkpointer
from vipra_jax.train.log import MetricLogger
from vipra_jax.train.snapshots import Snapshots
from vipra_jax.train.state import TrainState


def fit(
    state: TrainState,
    train_step: Callable[[TrainState, Any], tuple[TrainState, dict]],
    batch_fn: Callable[[int], Any],
    steps: int,
    *,
    checkpointer: Checkpointer | None = None,
    logger: MetricLogger | None = None,
    log_every: int = 10,
    desc: str = "train",
    snapshots: Snapshots | None = None,
) -> tuple[TrainState, dict]:
    """Run `train_step` until `steps` optimiser steps are done; returns (state, last metrics). `snapshots` keeps the
    parameters at its steps (written before that step's checkpoint, so a resumed run has them all)."""
    if checkpointer is not None:
        restored = checkpointer.restore_latest(state)
        if restored is not None:
            state = restored
            print(f"resumed {desc} from step {int(state.step)} of {steps}", file=sys.stderr)
    start = int(state.step)
    if snapshots is not None:
        snapshots.check_resumed(start)
    if logger is not None:
        logger.truncate_after(start)
    metrics: dict = {}
    t_last, n_last = time.perf_counter(), start
    bar = tqdm(total=steps, initial=start, desc=desc, unit="step", disable=None)
    for step in range(start, steps):
        state, metrics = train_step(state, batch_fn(step))
        done = step + 1
        if logger is not None and (done % log_every == 0 or done == steps):
            metrics = jax.device_get(metrics)
            now = time.perf_counter()
            rate = (done - n_last) / max(now - t_last, 1e-9)
            t_last, n_last = now, done
            row = logger.log(done, metrics, {"steps_per_s": rate})
            bar.set_postfix(loss=f"{row.get('loss', float('nan')):.4f}")
        if snapshots is not None:
            snapshots.maybe_save(done, state)
        if checkpointer is not None:
            checkpointer.maybe_save(done, state, force=done == steps)
        bar.update(1)
    bar.close()
    if checkpointer is not None:
        checkpointer.manager.wait_until_finished()
    return state, jax.device_get(metrics)
