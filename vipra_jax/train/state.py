"""A functional train state over an NNX model and the jitted train step built from a loss function.

The model is split once into a static graph definition, its `nnx.Param`s (optimised) and every other variable
(buffers such as NSVQ usage counts, which the forward pass may update). The step is a pure function
`(state, batch, frozen) -> (state, metrics)`; `frozen` carries weights that are never optimised (LPIPS) as an
argument, never a closure constant, so XLA does not fold them into the program.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import optax
from flax import nnx, struct
from jaxtyping import Array


@struct.dataclass
class TrainState:
    step: Array  # int32 scalar: optimiser steps done
    params: nnx.State
    buffers: nnx.State
    opt_state: optax.OptState
    rng: Array  # uint32[2] PRNG key (raw, so checkpoints hold plain arrays)


def split_model(model: nnx.Module) -> tuple[nnx.GraphDef, nnx.State, nnx.State]:
    graphdef, params, buffers = nnx.split(model, nnx.Param, ...)
    return graphdef, params, buffers


def init_state(model: nnx.Module, tx: optax.GradientTransformation, seed: int) -> tuple[nnx.GraphDef, TrainState]:
    """The train state of a built model (its values wherever they live: host arrays, one device, sharded)."""
    graphdef, params, buffers = split_model(model)
    state = TrainState(
        step=jax.numpy.int32(0),
        params=params,
        buffers=buffers,
        opt_state=tx.init(params),
        rng=jax.random.PRNGKey(seed),
    )
    return graphdef, state


def abstract_state(
    make_model: Callable[[], nnx.Module], tx: optax.GradientTransformation, seed: int
) -> tuple[nnx.GraphDef, TrainState]:
    """The train state's structure, shapes and dtypes (`jax.ShapeDtypeStruct` leaves); nothing is allocated."""
    graphdef = nnx.split(nnx.eval_shape(make_model), nnx.Param, ...)[0]
    return graphdef, jax.eval_shape(lambda: init_state(make_model(), tx, seed)[1])


def init_sharded_state(
    make_model: Callable[[], nnx.Module],
    tx: optax.GradientTransformation,
    seed: int,
    shardings: Callable[[TrainState], Any],
) -> tuple[nnx.GraphDef, TrainState, Any]:
    """Build the model and its optimiser state inside one jit whose outputs are laid out by `shardings(abstract)`:
    each device computes only its own shard of every parameter and moment, so a model larger than one device's
    memory is never materialised whole (the eager alternative builds it on device 0, then moves it). Returns
    (graphdef, state, the state's shardings). The values equal an eager build's: the same PRNG draws, in one program.
    """
    graphdef, abstract = abstract_state(make_model, tx, seed)
    state_sh = shardings(abstract)
    state = jax.jit(lambda: init_state(make_model(), tx, seed)[1], out_shardings=state_sh)()
    return graphdef, state, state_sh


LossFn = Callable[[nnx.Module, Any, Array, Array, Any], tuple[Array, dict[str, Array]]]
PostUpdate = Callable[[nnx.Module, Array, Array], dict[str, Array]]


def make_train_step(
    graphdef: nnx.GraphDef,
    tx: optax.GradientTransformation,
    loss_fn: LossFn,
    post_update: PostUpdate | None = None,
) -> Callable[[TrainState, Any, Any], tuple[TrainState, dict[str, Array]]]:
    """`loss_fn(model, batch, step, key, frozen) -> (loss, metrics)` may update the model's buffers in place;
    `post_update(model, completed_steps, key) -> metrics` runs after the optimiser update (e.g. dead-code
    replacement) and may change parameters and buffers. Jit the result (with shardings where wanted)."""

    def train_step(state: TrainState, batch, frozen=None):
        rng, k_loss, k_post = jax.random.split(state.rng, 3)

        model = nnx.merge(graphdef, state.params, state.buffers)

        def objective(model):
            return loss_fn(model, batch, state.step, k_loss, frozen)

        # nnx's grad (not jax's), so the loss may update the model's buffers in place
        grad_fn = nnx.value_and_grad(objective, argnums=nnx.DiffState(0, nnx.Param), has_aux=True)
        (loss, metrics), grads = grad_fn(model)
        buffers = split_model(model)[2]
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {**metrics, "grad_norm": optax.tree.norm(grads)}
        step = state.step + 1
        if post_update is not None:
            model = nnx.merge(graphdef, params, buffers)
            metrics.update(post_update(model, step, k_post))
            _, params, buffers = split_model(model)
        return TrainState(step, params, buffers, opt_state, rng), metrics

    return train_step
