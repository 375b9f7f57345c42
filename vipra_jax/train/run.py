"""One training run of a stage: shard the state over every device, jit the step, fit with logs and checkpoints.

Every training stage (latent, tokenizer, pretrain) goes through `train_model`; only its loss, batches and model
differ. The work directory keeps `metrics.jsonl`, TensorBoard events and the checkpoints a killed run resumes from.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
from flax import nnx

from vipra_jax.config import ConfigError, OptimConfig, RunConfig, TrainRuntime
from vipra_jax.train import sharding
from vipra_jax.train.checkpoint import Checkpointer
from vipra_jax.train.log import MetricLogger
from vipra_jax.train.loop import fit
from vipra_jax.train.optim import build_optimizer
from vipra_jax.train.snapshots import Snapshots, check_snapshot_steps
from vipra_jax.train.state import (
    LossFn,
    PostUpdate,
    abstract_state,
    init_sharded_state,
    init_state,
    make_train_step,
    split_model,
)


def train_model(
    model: nnx.Module | Callable[[], nnx.Module],
    optim: OptimConfig,
    loss_fn: LossFn,
    batch_fn: Callable[[int], Any],
    run: RunConfig,
    runtime: TrainRuntime,
    work_dir: Path,
    *,
    seed: int,
    section: str = "train",
    lr_multipliers: tuple[tuple[str, float], ...] = (),
    post_update: PostUpdate | None = None,
    frozen: Any = None,
) -> tuple[nnx.Module, dict]:
    """Train a model as a section's `optim`, `run` and `runtime` parts say; returns (the trained model on the host,
    the last logged metrics). `section` names the config section in errors and on the progress bar.

    `model` is either a function that builds it (fresh weights: built sharded inside one jit, see
    `init_sharded_state`) or a built module whose weights came from elsewhere (a checkpoint, pretrained weights);
    build the latter from host arrays (`nnx.eval_shape` + numpy values) and it too reaches the devices only as shards.
    The step donates the state, so the old parameters and moments are freed as the new ones are written.
    `run.snapshot_steps` keeps the weights at those steps in `work_dir/snapshots` (`vipra_jax.train.snapshots`).
    """
    snapshot_steps = check_snapshot_steps(run.snapshot_steps, run.steps, section)
    mesh = sharding.make_mesh(fsdp=run.fsdp)
    if run.batch_size % mesh.size:
        raise ConfigError(f"{section}.run.batch_size: {run.batch_size} is not divisible by the {mesh.size} devices")
    shard = lambda tree: sharding.tree_shardings(tree, mesh)  # noqa: E731
    if not isinstance(model, nnx.Module) and mesh.size == 1:
        # one device holds everything either way; the eager build keeps earlier artifacts' bits (XLA fuses
        # `normal * stddev` initialisers inside a jit and moves some embedding values by one ulp)
        model = model()
    if isinstance(model, nnx.Module):
        tx = build_optimizer(optim, nnx.state(model, nnx.Param), lr_multipliers)
        graphdef, params, buffers = split_model(model)
        graphdef, abstract = abstract_state(lambda: nnx.merge(graphdef, params, buffers), tx, seed)
        state_sh = shard(abstract)
        params, buffers = jax.device_put((params, buffers), (state_sh.params, state_sh.buffers))
        state = jax.jit(lambda p, b: init_state(nnx.merge(graphdef, p, b), tx, seed)[1], out_shardings=state_sh)(
            params, buffers
        )
    else:
        tx = build_optimizer(optim, nnx.state(nnx.eval_shape(model), nnx.Param), lr_multipliers)
        graphdef, state, state_sh = init_sharded_state(model, tx, seed, shard)
    step_fn = make_train_step(graphdef, tx, loss_fn, post_update)
    jitted = jax.jit(step_fn, out_shardings=(state_sh, None), donate_argnums=0)
    logger = MetricLogger(work_dir / "metrics.jsonl", work_dir / "tensorboard")
    checkpointer = Checkpointer(work_dir / "checkpoints", runtime.checkpoint_every, runtime.max_to_keep)
    try:
        state, last = fit(
            state,
            lambda s, b: jitted(s, b, frozen),
            lambda step: sharding.shard_batch(batch_fn(step), mesh),
            run.steps,
            checkpointer=checkpointer,
            logger=logger,
            log_every=run.log_every,
            desc=f"{section} {work_dir.name}",  # the build's id: `resumed latent 1a2b... from step N`
            snapshots=Snapshots(work_dir, snapshot_steps, graphdef) if snapshot_steps else None,
        )
    finally:
        checkpointer.close()
        logger.close()
    trained = nnx.merge(graphdef, jax.device_get(state.params), jax.device_get(state.buffers))
    return trained, last
