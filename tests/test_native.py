"""Native physics (`physics.backend native`, MuJoCo C): the MJX episodes, deterministic, through collect and eval."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from evals import scoring
from evals.closed_loop import ClosedLoop, EpisodeSpec, ExpertPolicy, LoopConfig, evaluate, hold_still
from stages import collect
from stages import evaluate as eval_stage
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Store, artifact_id
from vipra_jax.data import read_episode
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig
from vipra_jax.envs.native import NativeEnv, NativePhysics, native_model
from vipra_jax.envs.scene import PhysicsConfig

# Two of the expert's grid episodes, 12 steps (the thread-count check needs no whole episode).
SHORT = [EpisodeSpec(t, T.GRID, e, 0, 12) for t, e in ((0, 1), (1, 7))]


@pytest.fixture(scope="module")
def env(expert_env):
    return expert_env  # BridgeEnv(EnvConfig(image_size=32, render=False))


def _expert(env, backend, specs, threads=0, segment=60):
    loop = LoopConfig(execute=1, segment=segment, backend=backend, threads=threads)
    return evaluate(env, ExpertPolicy(env), specs, seed=0, num_envs=len(specs), loop=loop)


@pytest.mark.slow
def test_the_backend_switch_gives_the_same_expert_episodes(env, expert_episodes):
    """The expert's episodes of tests/conftest.py (their MJX run shared with tests/test_eval.py), on MuJoCo C."""
    specs, mjx_out = expert_episodes
    native_out = _expert(env, "native", specs)
    m_mjx = scoring.episode_metrics(mjx_out.steps, mjx_out.horizon)
    m_nat = scoring.episode_metrics(native_out.steps, native_out.horizon)
    for k in ("success", "grasp", "consecutive_grasp", "moved_correct", "moved_wrong"):
        assert m_nat[k].tolist() == m_mjx[k].tolist(), k
    assert m_nat["success"].tolist() == [1.0] * 4
    # float64 C vs float32 MJX and their colliders: the same phases, a step or so apart
    assert np.abs(m_nat["first_success_step"] - m_mjx["first_success_step"]).max() <= 3
    # the approach (first 10 steps) reads object poses that neither engine has moved yet: translations and gripper
    # agree closely. Not the yaw: carrot grid 7 lies at 90 degrees, where either turn (+-0.2 rad) is the nearest
    # grasp yaw, and the last bit of its float64-vs-float32 quaternion picks the side.
    both = np.stack([native_out.actions[:, :10], mjx_out.actions[:, :10]])
    assert np.abs(both[0][..., [0, 1, 2, 6]] - both[1][..., [0, 1, 2, 6]]).max() < 1e-3
    assert np.allclose(np.abs(both[..., 5]), np.abs(both[0, ..., 5]), atol=1e-3)
    assert not np.array_equal(native_out.actions, mjx_out.actions)  # two engines, not one run twice


def test_native_is_deterministic_at_any_thread_count(env):
    runs = [_expert(env, "native", SHORT, threads=n, segment=12) for n in (1, 2, 2)]
    for r in runs[1:]:
        for k in runs[0].steps:
            np.testing.assert_array_equal(r.steps[k], runs[0].steps[k])
        np.testing.assert_array_equal(r.actions, runs[0].actions)
    assert runs[0].policy_calls.tolist() == [12, 12]


@pytest.fixture(scope="module")
def native(env):
    return NativeEnv(env, 2, threads=1)


def test_native_data_has_mjx_shapes_and_the_reset_pose(env, native):
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    task, zeros = jnp.array([2, 3]), jnp.zeros(2, jnp.int32)
    s = native.reset_to(keys, task, zeros, jnp.array([0, 5]), zeros)
    m = env.mj_model
    d = s.data
    assert d.qpos.shape == (2, m.nq) and d.xpos.shape == (2, m.nbody, 3) and d.geom_xmat.shape == (2, m.ngeom, 3, 3)
    assert d.site_xmat.shape == (2, m.nsite, 3, 3) and d.contact_dist.shape == (2, m.npair)
    assert d.qpos.dtype == jnp.float32
    np.testing.assert_allclose(d.site_xpos[:, env.tcp_site], np.tile(env.cfg.home_tcp, (2, 1)), atol=2e-3)
    # objects start 1 mm above the table: every object-table pair reports about +1 mm, no false touches
    table = m.geom("table").id
    on_table = np.asarray(d.contact_geom[0, :, 0] == table) & (
        np.asarray(env.tables.geom_object)[d.contact_geom[0, :, 1]] >= 0
    )
    assert on_table.sum() >= 8 and np.all(np.abs(np.asarray(d.contact_dist)[:, on_table] - 1e-3) < 5e-4)
    assert s.metrics["grasp"].tolist() == [0.0, 0.0] and s.metrics["success"].tolist() == [0.0, 0.0]
    # the model is the env's plus sensors: same sizes, and the sensors leave the dynamics bit-identical
    nm = native_model(env)
    sizes = lambda x: (x.nq, x.nv, x.nbody, x.ngeom, x.npair)  # noqa: E731
    assert sizes(nm) == sizes(m) and nm.nsensordata == m.npair
    np.testing.assert_array_equal(_squeeze_a_cube(nm), _squeeze_a_cube(m))


def test_native_env_has_the_contract_of_the_vmapped_env(env, native):
    assert native.unwrapped is env and native.backend == "native" and native.action_size == env.action_size == 7
    assert native.observation_size == env.observation_size == {"proprio": (8,)}
    assert native.n_substeps == env.n_substeps == native.physics.substeps and native.dt == env.dt
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    s = native.reset(keys)  # drawn as jax.vmap(env.reset) draws: the task and episode from the key
    key, task, variant, episode, embodiment = jax.vmap(env.draw)(keys)
    assert s.info["layout"].task.tolist() == task.tolist() and set(variant.tolist()) == {T.RANDOM}
    again = native.reset_to(key, task, variant, episode, embodiment)
    np.testing.assert_array_equal(s.data.qpos, again.data.qpos)
    np.testing.assert_array_equal(s.obs["proprio"], again.obs["proprio"])
    assert not np.array_equal(s.data.qpos[0], s.data.qpos[1])


def _squeeze_a_cube(model, steps=300):
    """qpos after the gripper closes on a cube and the weld target lifts (MuJoCo C, one world)."""
    d = mujoco.MjData(model)
    cube = model.jnt_qposadr[model.joint("green_cube").id]
    d.qpos[cube : cube + 3] = (0.22, 0.0, 0.016)
    d.mocap_pos[0], d.mocap_quat[0] = (0.22, 0.0, 0.03), (0.7071068, 0, 0.7071068, 0)
    for t in range(steps):
        d.ctrl[0] = 0.014 if t >= 100 else 0.037
        d.mocap_pos[0, 2] = 0.03 + 0.0004 * max(t - 200, 0)
        mujoco.mj_step(model, d)
    return d.qpos.copy()


def test_native_refuses_what_it_cannot_run():
    with pytest.raises(ValueError, match="weld controller only, got controller 'ik'"):
        NativePhysics(BridgeEnv(EnvConfig(render=False, physics=PhysicsConfig(controller="ik"))), 2)
    with pytest.raises(ValueError, match="physics.backend: expected one of"):
        ClosedLoop(BridgeEnv(EnvConfig(render=False)), hold_still(), 2, 0, backend="bullet")
    with pytest.raises(C.ConfigError, match="physics.backend: expected one of 'mjx', 'native'"):
        C.parse_args(["--physics.backend", "bullet"])


def test_backend_is_a_command_line_switch_that_changes_collect_and_eval_ids():
    cfg, _ = C.parse_args(["--preset", "tiny", "--physics.backend", "native", "--physics.threads", "2"])
    assert cfg.physics.backend == "native" and cfg.physics.threads == 2
    base = C.preset("tiny")
    for stage in (collect.VIDEOS, collect.DEMOS, eval_stage.EVAL, eval_stage.EVAL_SCRATCH, eval_stage.EVAL_VISUOMOTOR):
        ids = {
            artifact_id(stage.name, stage.schema_version, stage.config_of(c), {}, 0, code_version=stage.code.version)
            for c in (base, cfg)
        }
        assert len(ids) == 2, stage.name


def test_a_short_native_collect(tmp_path):
    cfg = C.override(
        C.preset("tiny"),
        {
            "physics.backend": "native",
            "collect.demo_episodes": 2,
            "collect.val_demo_episodes": 0,
            "collect.max_steps": 6,
            "collect.num_envs": 2,
        },
    )
    art = build(collect.DEMOS, cfg, 0, Store(tmp_path))
    assert art.config["physics"] == {"backend": "native", "threads": 0}
    files = sorted(p for p in art.manifest["files"] if p.endswith(".mcap"))
    assert len(files) == 2
    demo = read_episode(art.file(files[1]))
    assert demo.meta.task == "carrot_on_plate" and demo.actions.shape == (6, 7) and demo.proprio.shape == (6, 8)
    assert demo.frames.shape == (6, 64, 64, 3) and demo.frames.std() > 5
    # the expert heads for the carrot: the TCP moves, and the actions are the expert's clamped deltas
    assert np.linalg.norm(demo.proprio[-1, :3] - demo.proprio[0, :3]) > 0.05
    assert np.abs(demo.actions[:, :3]).max() <= 0.05 and set(np.unique(demo.actions[:, 6])) == {1.0}
    again = build(collect.DEMOS, cfg, 0, Store(tmp_path / "again"))
    assert again.manifest["payload_digest"] == art.manifest["payload_digest"]
