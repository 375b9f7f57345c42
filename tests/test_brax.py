"""The env contract under brax: `reset(rng)`, sizes, the dense reward and state observation, brax's wrappers, PPO."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

from vipra_jax.envs import tasks as T
from vipra_jax.envs.brax_wrappers import FIRST, RNG, ScaledActions, action_scale, wrap_for_brax_training
from vipra_jax.envs.bridge_env import REACH_SHARPNESS, STATE_DIM, BridgeEnv, EnvConfig, State
from vipra_jax.envs.control import ControlLimits

# ------------------------------------------------------------------ brax's wrappers on a physics-free env


class CountingEnv:
    """The contract without physics: `data` is a position the action moves, the goal is drawn at reset, the env's
    own episode ends after 3 steps (its `info["step"]`), as BridgeEnv's ends at the task's step limit."""

    action_size = 1
    limit = 3

    @property
    def unwrapped(self):
        return self

    def reset(self, rng):
        goal = jax.random.uniform(rng, ())
        info = {"step": jnp.int32(0), "goal": goal}
        zero = jnp.float32(0.0)
        return State({"x": zero}, {"state": jnp.stack([zero, goal])}, zero, zero, {"dist": goal}, info)

    def step(self, state, action):
        x = state.data["x"] + action[0]
        step = state.info["step"] + 1
        goal = state.info["goal"]
        dist = jnp.abs(x - goal)
        return state.replace(
            data={"x": x},
            obs={"state": jnp.stack([x, goal])},
            reward=-dist,
            done=(step >= self.limit).astype(jnp.float32),
            metrics={"dist": dist},
            info={**state.info, "step": step},
        )


def _run(env, steps, worlds=2):
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    s = reset(jax.random.split(jax.random.PRNGKey(0), worlds))
    out = [s]
    for _ in range(steps):
        s = step(s, jnp.ones((worlds, 1)))
        out.append(s)
    return out


@pytest.mark.parametrize("full_reset", [False, True])
def test_auto_reset_starts_the_envs_next_episode_and_leaves_the_episode_sums_to_brax(full_reset):
    states = _run(wrap_for_brax_training(CountingEnv(), episode_length=10, full_reset=full_reset), 7)
    done = np.array([s.done for s in states])[:, 0]
    assert done.tolist() == [0, 0, 0, 1, 0, 0, 1, 0]  # the env's own end, every 3 steps
    step = np.array([s.info["step"] for s in states])[:, 0]
    assert step.tolist() == [0, 1, 2, 0, 1, 2, 0, 1]  # restored with the episode, so it never passes the limit
    x = np.array([s.data["x"] for s in states])[:, 0]
    np.testing.assert_allclose(x, [0, 1, 2, 0, 1, 2, 0, 1])
    goals = np.array([s.info["goal"] for s in states])  # [t, world]
    # episode sums: the final step's state holds the whole episode's (brax's EpisodeWrapper), then they restart
    ep = states[3].info["episode_metrics"]
    first = -np.abs(np.array([1.0, 2.0, 3.0])[:, None] - goals[0]).sum(0)
    np.testing.assert_allclose(ep["sum_reward"], first, rtol=1e-6)
    np.testing.assert_allclose(ep["length"], [3, 3])
    assert states[4].info["episode_metrics"]["length"].tolist() == [1, 1]
    if full_reset:  # a new draw per episode, different per world, carried keys advancing
        assert RNG in states[0].info and FIRST not in states[0].info
        assert np.all(goals[3] != goals[0]) and goals[3, 0] != goals[3, 1] and np.all(goals[6] != goals[3])
    else:  # every episode of a world replays its first
        assert FIRST in states[0].info
        np.testing.assert_array_equal(goals[3], goals[0])
        np.testing.assert_array_equal(goals[6], goals[0])


def test_episode_length_truncates_before_the_envs_own_end():
    states = _run(wrap_for_brax_training(CountingEnv(), episode_length=2), 4)
    assert [float(s.done[0]) for s in states] == [0, 0, 1, 0, 1]
    assert [float(s.info["truncation"][0]) for s in states] == [0, 0, 1, 0, 1]
    assert [int(s.info["step"][0]) for s in states] == [0, 1, 0, 1, 0]


def test_wrappers_refuse_what_they_cannot_do():
    with pytest.raises(ValueError, match="randomization_fn"):
        wrap_for_brax_training(CountingEnv(), randomization_fn=lambda sys: (sys, None))
    with pytest.raises(ValueError, match="action scale"):
        ScaledActions(CountingEnv(), np.ones(7))
    scale = action_scale(ControlLimits(max_translation=0.05, max_rotation=0.25), (False, False, True))
    np.testing.assert_allclose(scale, [0.05, 0.05, 0.05, 0, 0, 0.25, 1])


# ------------------------------------------------------------------ BridgeEnv behind the contract


@pytest.fixture(scope="module")
def env():
    return BridgeEnv(EnvConfig(render=False, tasks=("stack_cube",), reward="reach_grasp", state_obs=True))


def test_config_refuses_unknown_draws_and_rewards():
    for field, kwargs in (("env.variant", {"variant": "grid2"}), ("env.reward", {"reward": "dense"})):
        with pytest.raises(ValueError, match=field):
            EnvConfig(**kwargs)
    with pytest.raises(ValueError, match="env.embodiment"):
        EnvConfig(embodiment=2)


def test_sizes_rates_and_draws(env):
    assert env.action_size == 7 and env.unwrapped is env and env.backend == "mjx"
    assert env.observation_size == {"proprio": (8,), "state": (STATE_DIM,)}  # no "image": render is off
    assert env.n_substeps == 40 and env.dt == pytest.approx(0.2) and env.n_substeps * env.sim_dt == env.dt
    draw = jax.jit(jax.vmap(env.draw))
    key, task, variant, episode, embodiment = draw(jax.random.split(jax.random.PRNGKey(1), 64))
    assert set(task.tolist()) == {T.TASK_INDEX["stack_cube"]}  # only the scene's task
    assert set(variant.tolist()) == {T.RANDOM} and set(embodiment.tolist()) == {0}
    assert int(episode.min()) >= 0 and int(episode.max()) < T.EPISODES_PER_GRID and len(set(episode.tolist())) > 10
    again = draw(jax.random.split(jax.random.PRNGKey(1), 64))
    for a, b in zip((key, task, episode), (again[0], again[1], again[3]), strict=True):
        np.testing.assert_array_equal(a, b)
    full = BridgeEnv(EnvConfig(render=False, variant="grid", embodiment=1))  # every task's objects
    _, tasks, variant, _, embodiment = jax.vmap(full.draw)(jax.random.split(jax.random.PRNGKey(2), 200))
    assert set(tasks.tolist()) == set(range(len(T.TASKS)))
    assert set(variant.tolist()) == {T.GRID} and set(embodiment.tolist()) == {1}


def test_reset_draws_from_the_config_and_observes_the_state(env):
    reset = jax.jit(env.reset)
    s = reset(jax.random.PRNGKey(3))
    assert int(s.info["layout"].task) == T.TASK_INDEX["stack_cube"] and "image" not in s.obs
    assert s.obs["proprio"].shape == (8,) and s.obs["state"].shape == (STATE_DIM,)
    assert all(v.dtype == jnp.float32 for v in s.metrics.values()) and "grasp_run" not in s.metrics
    state, d = np.asarray(s.obs["state"]), s.data
    source = np.asarray(d.xpos[env.object_body[T.SOURCE[T.TASK_INDEX["stack_cube"]]]])
    target = np.asarray(d.xpos[env.object_body[T.TARGET[T.TASK_INDEX["stack_cube"]]]])
    np.testing.assert_allclose(state[:3], s.obs["proprio"][:3])  # tcp
    np.testing.assert_allclose(state[3], s.obs["proprio"][7])  # gripper opening
    np.testing.assert_allclose(state[4:7], source, atol=1e-6)
    np.testing.assert_allclose(state[7:10], target, atol=1e-6)
    np.testing.assert_allclose(state[10:], source - state[:3], atol=1e-6)
    # the dense reward: the reach term of the current distance, plus the grasp indicator (0 at reset)
    reward = env.step_reward(d, s.info["layout"], s.metrics)
    np.testing.assert_allclose(reward, 1 - np.tanh(REACH_SHARPNESS * np.linalg.norm(state[10:])), rtol=1e-5)
    # the same key, the same episode; another key, another layout
    np.testing.assert_array_equal(reset(jax.random.PRNGKey(3)).data.qpos, d.qpos)
    assert not np.array_equal(reset(jax.random.PRNGKey(4)).info["layout"].source_pose, s.info["layout"].source_pose)


def test_brax_evaluators_wrapper_traces_over_the_env(env):
    """brax's evaluator wraps the training chain in `EvalWrapper`, which adds `metrics["reward"]` outside the
    episode wrapper's scan: the env's step keeps the metric keys it is given, so the scan's carry keeps its
    structure (a PPO run with evaluations failed here on an H100, 2026-12-22). Traced, not compiled."""
    eval_env = brax_training.EvalWrapper(wrap_for_brax_training(env, episode_length=4))
    state = jax.eval_shape(eval_env.reset, jax.ShapeDtypeStruct((2, 2), jnp.uint32))
    out = jax.eval_shape(eval_env.step, state, jax.ShapeDtypeStruct((2, env.action_size), jnp.float32))
    assert "reward" in state.metrics and set(out.metrics) == set(state.metrics)
    assert out.metrics["reward"].shape == (2,) and out.info["eval_metrics"].episode_steps.shape == (2,)


# ------------------------------------------------------------------ brax's PPO drives it


@pytest.mark.slow
def test_brax_ppo_trains_a_state_policy_on_the_dense_reward():
    from vipra_jax.train import ppo

    cfg = ppo.PPOConfig(
        num_timesteps=64,
        num_envs=4,
        episode_length=8,
        unroll_length=4,
        batch_size=4,
        num_minibatches=2,
        num_updates_per_batch=1,
        hidden=(16, 16),
        num_evals=1,
        run_evals=False,  # the evaluator's unroll would compile the physics twice more (and its reset gets 0 worlds)
        log_training_metrics=True,
        training_metrics_steps=16,
        full_reset=False,
    )
    rows = []
    make_policy, params, _ = ppo.train(cfg, lambda step, metrics: rows.append((step, metrics)))
    normalizer, policy, value = params
    assert normalizer.mean["state"].shape == (STATE_DIM,) and normalizer.mean["proprio"].shape == (8,)
    assert int(normalizer.count.to_numpy()) == 64  # every env step's observation went into the running statistics
    leaves = jax.tree.leaves(policy)
    assert leaves and all(np.all(np.isfinite(x)) for x in leaves + jax.tree.leaves(value))
    # brax's episode logger: 8-step episodes of the dense reward, whose reach term is positive at every step
    episodes = [m for _, m in rows if "episode/sum_reward" in m]
    assert episodes, rows
    assert all(np.isfinite(m["episode/sum_reward"]) and 0 < m["episode/sum_reward"] <= 2 * 8 for m in episodes)
    assert all(m["episode/length"] == 8 for m in episodes)
    obs = {"proprio": jnp.zeros((3, 8)), "state": jnp.zeros((3, STATE_DIM))}
    action, _ = make_policy(params, deterministic=True)(obs, jax.random.PRNGKey(0))
    assert action.shape == (3, 7) and np.all(np.abs(np.asarray(action)) <= 1)
