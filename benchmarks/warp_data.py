"""MJX-Warp data for the benchmarks that run MJX's Warp implementation (`native_consistency.py`, `sim_throughput.py`
with `--backend warp`): one place for its buffer sizes."""

from __future__ import annotations

import mujoco
from mujoco import mjx

# contacts across all worlds (per world: the scene's 37 pairs with room), constraint rows per world
CONTACTS_PER_WORLD = 96
CONSTRAINTS = 512


def warp_data(m: mujoco.MjModel, worlds: int) -> mjx.Data:
    """A fresh `mjx.Data` of `m` for the Warp implementation, sized for `worlds` worlds (call it under `jax.vmap`)."""
    return mjx.make_data(m, impl="warp", naconmax=CONTACTS_PER_WORLD * worlds, njmax=CONSTRAINTS)
