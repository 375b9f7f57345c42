"""`physics.backend warp` (`vipra_jax/envs/warp.py`): the Bridge env on MuJoCo Warp, inside the jit. The refusal without
warp-lang runs everywhere; the rest needs warp-lang (`pip install -e '.[warp]'`; CPU or CUDA GPU) and skips in one
line without it. One task's model (the carrot's) keeps the compiles short."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evals import scoring
from evals.closed_loop import STEP_METRICS, ClosedLoop, EpisodeSpec, ExpertPolicy, LoopConfig, evaluate, hold_still
from vipra_jax import config as C
from vipra_jax.envs import tasks as T
from vipra_jax.envs import warp as W
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig

ROOT = Path(__file__).resolve().parents[1]
CFG = EnvConfig(render=False, tasks=("carrot_on_plate",))
CARROT = T.TASK_INDEX["carrot_on_plate"]
LAYOUTS = (0, 9, 17)  # grid episodes: three positions and yaws of the carrot and the plate
needs_warp = pytest.mark.skipif(
    importlib.util.find_spec("warp") is None,
    reason="warp-lang is not installed (pip install -e '.[warp]'): the warp backend cannot run",
)


def test_the_backend_refuses_in_one_line_without_warp_lang(monkeypatch):
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "warp" else find_spec(name, *a))
    for make in (lambda: W.WarpEnv(CFG), lambda: ClosedLoop(BridgeEnv(CFG), hold_still(), 2, 0, backend="warp")):
        with pytest.raises(ValueError) as err:
            make()
        assert str(err.value) == (
            "physics.backend warp: needs the warp-lang package (pip install -e '.[warp]'), not installed"
        )
    with pytest.raises(C.ConfigError, match=r"^physics.backend: expected one of 'mjx', 'native', 'warp', got 'bul"):
        C.parse_args(["--physics.backend", "bullet"])
    cfg, _ = C.parse_args(["--physics.backend", "warp"])  # the switch itself parses without the package
    assert cfg.physics.backend == "warp"


def test_buffers_are_sized_by_the_vmap_the_physics_runs_under():
    worlds = W.per_world_buffers(lambda n, x: x * 0 + n)
    assert float(worlds(jnp.float32(5.0))) == 1.0
    assert jax.jit(jax.vmap(worlds))(jnp.zeros(3)).tolist() == [3.0, 3.0, 3.0]
    scanned = jax.vmap(lambda x: jax.lax.scan(lambda c, _: (worlds(c), None), x, None, length=2)[0])
    assert jax.jit(scanned)(jnp.zeros(4)).tolist() == [4.0] * 4  # under a scan inside the vmap too


@pytest.fixture(scope="module")
def envs():
    return BridgeEnv(CFG), W.WarpEnv(CFG)


def _keys_and_layouts():
    """`reset_to`'s batched arguments but the variant (the grid's layouts do not depend on the keys)."""
    b = len(LAYOUTS)
    return (
        jax.random.split(jax.random.PRNGKey(0), b),
        jnp.full(b, CARROT),
        jnp.asarray(LAYOUTS),
        jnp.zeros(b, jnp.int32),
    )


@pytest.fixture(scope="module")
def warp_first(envs):
    """The carrot's LAYOUTS reset on Warp, and one step on from there."""
    keys, task, episode, zeros = _keys_and_layouts()
    warp_env = envs[1]
    s0 = jax.jit(jax.vmap(warp_env.reset_to))(keys, task, zeros + T.GRID, episode, zeros)
    down = jnp.tile(jnp.array([0.0, 0.0, -0.02, 0.0, 0.0, 0.0, 1.0]), (len(LAYOUTS), 1))
    return jax.device_get((s0, jax.jit(jax.vmap(warp_env.step))(s0, down)))


@pytest.fixture(scope="module")
def warp_expert(envs):
    """The scripted expert on the carrot's LAYOUTS through the closed loop with `backend="warp"` (45 steps: it
    places the carrot by step ~41)."""
    warp_env = envs[1]
    specs = [EpisodeSpec(CARROT, T.GRID, e, 0, 45) for e in LAYOUTS]
    loop = LoopConfig(execute=1, segment=15, backend="warp")
    return evaluate(warp_env, ExpertPolicy(warp_env), specs, seed=0, num_envs=len(specs), loop=loop)


@needs_warp
@pytest.mark.slow
def test_reset_and_step_give_the_env_state_on_a_native_shaped_view(envs, warp_first):
    warp_env = envs[1]
    s0, s1 = warp_first
    b, m = len(LAYOUTS), warp_env.mj_model
    assert isinstance(s0.data, W.WarpData) and isinstance(s1.data, W.WarpData)
    for s in (s0, s1):
        assert s.data.contact_dist.shape == (b, m.npair) and s.data.contact_geom.shape == (b, m.npair, 2)
        assert s.data.qacc_warmstart.shape == (b, m.nv) and s.data.qpos.shape == (b, m.nq)
        assert jax.tree.map(np.shape, s.obs) == {"proprio": (b, 8)} and s.reward.shape == s.done.shape == (b,)
    assert set(s1.metrics) == {*STEP_METRICS, "consecutive_grasp"} and not s1.info["diverged"].any()
    assert (s1.data.overflow & W.BUFFER_OVERFLOW).tolist() == [0] * b and s1.info["step"].tolist() == [1] * b
    # the objects rest 1 mm above the table (`BridgeEnv.initial`): their distance sensors say so
    table, owner = warp_env.tables.table, warp_env.tables.geom_object
    pairs = s0.data.contact_geom[0]
    resting = [i for i, (g1, g2) in enumerate(pairs) if table in (g1, g2) and owner[g1 + g2 - table] >= 0]
    assert len(resting) >= 2  # the carrot's and the plate's
    np.testing.assert_allclose(s0.data.contact_dist[:, resting], 1e-3, atol=2e-5)
    # the step moved the weld target 2 cm down and the TCP followed it part of the way; the warm start is carried
    dz = s1.obs["proprio"][:, 2] - s0.obs["proprio"][:, 2]
    assert np.all((dz < -0.005) & (dz > -0.021)) and np.abs(s1.data.qacc_warmstart).max() > 0


@needs_warp
@pytest.mark.slow
def test_the_scripted_expert_solves_the_carrot_layouts_on_warp(warp_expert):
    m = scoring.episode_metrics(warp_expert.steps, warp_expert.horizon)
    assert m["success"].tolist() == [1.0] * len(LAYOUTS) and m["consecutive_grasp"].tolist() == [1.0] * len(LAYOUTS)
    assert not warp_expert.steps["diverged"].any()


@needs_warp
@pytest.mark.slow
def test_the_mjx_env_follows_the_warp_trajectory_under_the_same_actions(envs, warp_first, warp_expert):
    """The expert's first 20 actions on Warp (approach, descent, grasp), replayed open loop through the MJX env."""
    mjx_env, steps = envs[0], 20
    keys, task, episode, zeros = _keys_and_layouts()

    @jax.jit
    def replay(actions):
        s0 = jax.vmap(mjx_env.reset_to)(keys, task, zeros + T.GRID, episode, zeros)

        def one(s, a):
            s = jax.vmap(mjx_env.step)(s, a)
            return s, (s.obs["proprio"][:, :3], s.metrics["grasp"])

        return s0, jax.lax.scan(one, s0, actions)[1]

    m0, (tcp, grasp) = jax.device_get(replay(jnp.asarray(warp_expert.actions[:, :steps].transpose(1, 0, 2))))
    w0 = warp_first[0]
    np.testing.assert_allclose(w0.data.xpos, m0.data.xpos, atol=1e-5)  # the same reset
    np.testing.assert_allclose(w0.obs["proprio"], m0.obs["proprio"], atol=1e-5)
    w_tcp = warp_expert.proprio[:, 1 : steps + 1, :3].transpose(1, 0, 2)  # the state after each action
    assert float(np.abs(w_tcp[-1] - w_tcp[0]).max()) > 0.03  # the arm moved
    assert float(np.linalg.norm(tcp - w_tcp, axis=-1).max()) < 1e-4  # 0.1 mm (measured: 0.015 mm)
    assert grasp.T.tolist() == warp_expert.steps["grasp"][:, :steps].tolist()  # grasped at the same steps
    assert grasp[-1].tolist() == [1.0] * len(LAYOUTS)


@needs_warp
@pytest.mark.slow
def test_a_world_whose_buffers_overflow_is_kept_and_flagged(monkeypatch):
    monkeypatch.setattr(W, "CONTACTS_PER_WORLD", 4)  # the carrot scene's sensors alone keep ~34 contacts a world
    env = W.WarpEnv(CFG)
    s0 = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 2))
    s1 = jax.jit(jax.vmap(env.step))(s0, jnp.tile(jnp.array([0.0, 0.0, -0.02, 0.0, 0.0, 0.0, 1.0]), (2, 1)))
    assert s1.info["diverged"].tolist() == [True, True] and s1.done.tolist() == [1.0, 1.0]
    np.testing.assert_array_equal(s1.data.qpos, s0.data.qpos)  # the last state that came through whole


EXIT_IN_FLIGHT = """
import jax
from vipra_jax.envs import warp as W
from vipra_jax.envs.bridge_env import EnvConfig
env = W.WarpEnv(EnvConfig(render=False, tasks=("carrot_on_plate",)))
state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 2))  # dispatched, never awaited
print("dispatched", flush=True)
"""


@needs_warp
@pytest.mark.slow
def test_a_process_exits_with_warp_physics_in_flight():
    """Without `warp._finish_in_flight` at exit this process hangs in the interpreter's shutdown (warp-lang 1.20.1)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_cpu_enable_concurrency_optimized_scheduler=false"}
    done = subprocess.run(
        [sys.executable, "-c", EXIT_IN_FLIGHT], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0 and "dispatched" in done.stdout, done.stderr[-2000:]
