"""The MJX Bridge suite: control, metrics, renderer, determinism, scripted expert (tiny resolution, CPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from vipra_jax.envs import ik
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig, check_action
from vipra_jax.envs.control import euler_to_mat, mat_to_quat, rotation_error, top_down
from vipra_jax.envs.metrics import finger_forces, step_metrics
from vipra_jax.envs.render import Camera, look_at
from vipra_jax.envs.scene import ARM_JOINTS, OBJECT_INDEX, OBJECTS, PhysicsConfig

SIZE = 32


@pytest.fixture(scope="module")
def env():
    return BridgeEnv(EnvConfig(image_size=SIZE))


@pytest.fixture(scope="module")
def reset(env):
    return jax.jit(env.reset_to)  # the variant traced too: one program for the grid and the random layouts


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def forward_metrics(env):
    """Metrics of a hand-made state: qpos -> mjx.forward -> step_metrics (one compile for all the cases)."""

    @jax.jit
    def fn(qpos, layout):
        data = mjx.forward(env.mjx_model, mjx.make_data(env.mjx_model).replace(qpos=qpos))
        settled = jnp.zeros((len(OBJECTS), 3)).at[:, :2].set(layout_xy(layout))
        return step_metrics(env.tables, data, layout, settled, jnp.int32(0)), data

    return fn


def layout_xy(layout):
    xy = jnp.zeros((len(OBJECTS), 2))
    return (
        xy.at[jnp.asarray(T.SOURCE)[layout.task]]
        .set(layout.source_pose[:2])
        .at[jnp.asarray(T.TARGET)[layout.task]]
        .set(layout.target_pose[:2])
    )


# ------------------------------------------------------------------ pure helpers


def test_rotation_helpers_round_trip():
    rpy = jnp.array([0.3, -0.2, 1.1])
    rot = euler_to_mat(rpy)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-6)
    q = mat_to_quat(rot)
    w, x, y, z = np.asarray(q)
    back = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(back, rot, atol=1e-5)
    down = top_down(jnp.float32(0.5))
    np.testing.assert_allclose(down[:, 0], [0, 0, -1], atol=1e-6)  # approach axis points down
    assert float(rotation_error(down, down)) < 1e-3 and abs(float(rotation_error(down, top_down(0.7))) - 0.2) < 1e-3


def test_grid_matches_simpler_layouts():
    assert T.GRIDS.shape == (4, 24, 6)
    spoon = T.GRIDS[T.TASK_INDEX["spoon_on_towel"]]
    # 12 ordered corner pairs x 2 yaws; SIMPLER's first episode: spoon at (-0.235, -0.075) -> robot frame
    np.testing.assert_allclose(spoon[0, :2], [0.147 + 0.235, 0.028 + 0.075], atol=1e-6)
    assert len({tuple(r[:2]) for r in spoon}) == 4 and len({tuple(np.round(r, 5)) for r in spoon}) == 24
    cube = T.GRIDS[T.TASK_INDEX["stack_cube"]]
    assert np.isclose(np.abs(cube[:12, 0] - cube[:12, 0].mean()).max(), 0.05)
    assert np.isclose(np.abs(cube[12:, 0] - cube[12:, 0].mean()).max(), 0.10)
    egg = T.GRIDS[T.TASK_INDEX["eggplant_in_basket"]]
    assert len({tuple(r[3:5]) for r in egg}) == 1  # the basket never moves


def test_random_and_held_out_variants_differ_in_appearance():
    key = jax.random.PRNGKey(3)
    tints = {}
    for variant in (T.RANDOM, T.HELD_OUT):
        lays = [T.sample_layout(jax.random.fold_in(key, i), 1, variant, 0) for i in range(16)]
        tints[variant] = np.abs(np.stack([np.asarray(lay.tint) for lay in lays]) - 1)
    assert tints[T.RANDOM].max() <= 0.12 + 1e-6 and tints[T.HELD_OUT].min() >= 0.15 - 1e-6
    a = T.sample_layout(key, 1, T.RANDOM, 0)
    b = T.sample_layout(key, 1, T.RANDOM, 0)
    np.testing.assert_array_equal(np.asarray(a.source_pose), np.asarray(b.source_pose))


def test_footprint_overlap_is_the_separating_axis_test():
    cube, spoon = OBJECT_INDEX["green_cube"], OBJECT_INDEX["spoon"]
    at = lambda x, y, yaw=0.0: jnp.array([x, y, yaw])  # noqa: E731
    # Two 3 cm cubes side by side: touching at 3 cm, apart beyond it; a margin grows both.
    assert bool(T.footprints_overlap(cube, at(0, 0), cube, at(0.029, 0)))
    assert not bool(T.footprints_overlap(cube, at(0, 0), cube, at(0.031, 0)))
    assert bool(T.footprints_overlap(cube, at(0, 0), cube, at(0.031, 0), margin=0.002))
    # A 15 cm spoon along x reaches 7.5 cm along x but 1.8 cm along y; turned by 90 degrees, the other way round.
    assert bool(T.footprints_overlap(spoon, at(0, 0), cube, at(0.085, 0)))
    assert not bool(T.footprints_overlap(spoon, at(0, 0), cube, at(0.0, 0.04)))
    assert not bool(T.footprints_overlap(spoon, at(0, 0, np.pi / 2), cube, at(0.04, 0)))
    # A cube turned by 45 degrees, diagonal to another: no axis of the upright cube separates them, its own do;
    # closer in, an edge of the turned cube cuts the upright one's corner.
    assert not bool(T.footprints_overlap(cube, at(0, 0), cube, at(0.03, 0.03, np.pi / 4)))
    assert bool(T.footprints_overlap(cube, at(0, 0), cube, at(0.024, 0.024, np.pi / 4)))


@pytest.mark.parametrize("variant", [T.RANDOM, T.HELD_OUT])
def test_random_layouts_never_start_with_interpenetrating_objects(variant):
    # An overlap at reset is pushed apart by the solver and a capsule then rolls away for the whole episode.
    keys = jax.random.split(jax.random.PRNGKey(7), 400)
    for spec in T.TASKS[:3]:  # the eggplant's region lies in the sink, away from the basket
        task = T.TASK_INDEX[spec.name]
        lays = jax.vmap(lambda k, task=task: T.sample_layout(k, task, variant, 0))(keys)
        overlap = jax.vmap(
            lambda a, b, task=task: T.footprints_overlap(T.SOURCE[task], a, T.TARGET[task], b, margin=0.005)
        )(lays.source_pose, lays.target_pose)
        assert not bool(overlap.any()), f"{spec.name}: {int(overlap.sum())} of 400 layouts overlap"


def test_bad_actions_are_refused_on_the_host():
    assert check_action(np.zeros((3, 7)), batch=3).dtype == np.float32
    with pytest.raises(ValueError, match=r"action: expected shape \[4, 7\].*got \(4, 6\)"):
        check_action(np.zeros((4, 6)), batch=4)
    with pytest.raises(ValueError, match=r"action: non-finite value nan at index \(1, 2\)"):
        check_action(np.array([[0.0] * 7, [0, 0, np.nan, 0, 0, 0, 1]]))
    with pytest.raises(ValueError, match="expected floats"):
        check_action(np.zeros(7, np.int32))


# ------------------------------------------------------------------ renderer and metrics on constructed states


def _place(env, qpos, name, xyz, yaw=0.0):
    adr = env.object_qpos[OBJECT_INDEX[name]]
    return qpos.at[adr : adr + 7].set(jnp.array([*xyz, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]))


def test_renderer_draws_each_object_at_its_projected_pixel(env, reset):
    state = reset(jax.random.PRNGKey(0), T.TASK_INDEX["stack_cube"], T.GRID, 0)
    layout = state.info["layout"]
    render = jax.jit(lambda d, lay: env.render(d, lay))
    rgb, depth, seg = (np.asarray(x) for x in render(state.data, layout))
    assert rgb.shape == (SIZE, SIZE, 3) and rgb.dtype == np.uint8
    cam = Camera(layout.camera_pos, layout.camera_target, 45.0)
    rot = np.asarray(look_at(cam.pos, cam.target))
    for name in ("green_cube", "yellow_cube"):
        centre = np.asarray(state.data.xpos[env.object_body[OBJECT_INDEX[name]]])
        p = rot.T @ (centre - np.asarray(cam.pos))  # camera frame: x right, y up, -z forward
        f = 1 / np.tan(np.deg2rad(45.0) / 2)
        col = int((p[0] / -p[2] * f + 1) / 2 * SIZE)
        row = int((1 - p[1] / -p[2] * f) / 2 * SIZE)
        gid = env.object_geoms[OBJECT_INDEX[name]]
        assert seg[row, col] in gid, name
        colour = rgb[row, col].astype(float)
        want = np.asarray(OBJECTS[OBJECT_INDEX[name]].rgba[:3])
        cos = colour @ want / (np.linalg.norm(colour) * np.linalg.norm(want))
        assert cos > 0.97, (name, colour, want)
        assert 0.2 < depth[row, col] < 1.0
    assert (seg == -1).sum() > 0 and (seg == env.tables.table).sum() > SIZE * SIZE // 4  # background and table


def test_metrics_on_constructed_states(env, forward_metrics):
    task = T.TASK_INDEX["stack_cube"]
    layout = T.sample_layout(jax.random.PRNGKey(0), task, T.GRID, 0)
    tx, ty = (float(v) for v in layout.target_pose[:2])
    base = jnp.asarray(env.home_qpos)
    base = _place(env, base, "yellow_cube", (tx, ty, 0.015))

    on_top, _ = forward_metrics(_place(env, base, "green_cube", (tx + 0.004, ty, 0.0449)), layout)
    assert on_top["success"] == 1 and on_top["src_on_target"] == 1 and on_top["moved_correct"] == 1

    beside, _ = forward_metrics(_place(env, base, "green_cube", (tx + 0.06, ty, 0.015)), layout)
    assert beside["success"] == 0 and beside["src_on_target"] == 0

    hovering, _ = forward_metrics(_place(env, base, "green_cube", (tx, ty, 0.09)), layout)
    assert hovering["success"] == 0  # above the target but not on it (dz rule)

    # Held: the cube between the pads at the TCP, fingers closed onto it (3 cm cube, pads 4 mm in from the joint).
    _, data = forward_metrics(base, layout)  # the compiled forward: eager MJX takes minutes here
    cube_forces = jax.jit(lambda d: finger_forces(env.tables, d, OBJECT_INDEX["green_cube"]))  # eager: ~10 s more
    tcp_pos = np.asarray(data.site_xpos[env.tcp_site])
    held = _place(env, base, "green_cube", tuple(tcp_pos))
    held = held.at[env.finger_qpos].set(0.0235).at[env.finger_qpos + 1].set(-0.0235)
    grasped, data = forward_metrics(held, layout)
    assert grasped["grasp"] == 1
    force = np.asarray(cube_forces(data))
    assert force[0, 1] > 1.0 and force[1, 1] < -1.0  # the cube pushes the left finger to +y, the right to -y
    open_ = held.at[env.finger_qpos].set(0.037).at[env.finger_qpos + 1].set(-0.037)
    assert forward_metrics(open_, layout)[0]["grasp"] == 0
    # Shifted 0.8 mm towards the left finger: it presses into the left pad and clears the right one.
    one_side = _place(env, held, "green_cube", tuple(tcp_pos + np.array([0.0, 0.0008, 0.0])))
    one, data = forward_metrics(one_side, layout)
    force = np.linalg.norm(np.asarray(cube_forces(data)), axis=-1)
    assert force[0] > 1.0 and force[1] == 0.0 and one["grasp"] == 0
    # Both pad tips pressed down onto the cube's top face: both fingers in contact with force, but the force is
    # along the approach axis, ~90 degrees from the opening direction, so not a grasp (it was, by contact alone).
    tips = _place(env, base, "green_cube", tuple(tcp_pos - np.array([0.0, 0.0, 0.022 + 0.015 - 0.0005])))
    tips = tips.at[env.finger_qpos].set(0.015).at[env.finger_qpos + 1].set(-0.015)
    pressed, data = forward_metrics(tips, layout)
    force = np.linalg.norm(np.asarray(cube_forces(data)), axis=-1)
    assert (force > 1.0).all() and pressed["grasp"] == 0


def test_carrot_touching_the_table_is_not_on_the_plate(env, forward_metrics):
    task = T.TASK_INDEX["carrot_on_plate"]
    layout = T.sample_layout(jax.random.PRNGKey(0), task, T.GRID, 0)
    tx, ty = (float(v) for v in layout.target_pose[:2])
    base = _place(env, jnp.asarray(env.home_qpos), "plate", (tx, ty, 0.006))
    on_plate, _ = forward_metrics(_place(env, base, "carrot", (tx, ty, 0.0279)), layout)
    assert on_plate["success"] == 1
    # Shifted so it lies half off the plate, resting on the table: xy and dz pass, the contact check fails.
    tilted = _place(env, base, "carrot", (tx + 0.07, ty, 0.0161))
    result, _ = forward_metrics(tilted, layout)
    assert result["success"] == 0


def test_eggplant_in_basket(env, forward_metrics):
    task = T.TASK_INDEX["eggplant_in_basket"]
    layout = T.sample_layout(jax.random.PRNGKey(0), task, T.GRID, 0)
    tx, ty = (float(v) for v in layout.target_pose[:2])
    base = _place(env, jnp.asarray(env.home_qpos), "basket", (tx, ty, 0.04))
    inside, _ = forward_metrics(_place(env, base, "eggplant", (tx, ty, 0.035)), layout)
    assert inside["success"] == 1
    outside, _ = forward_metrics(_place(env, base, "eggplant", (tx + 0.2, ty, 0.022)), layout)
    assert outside["success"] == 0


# ------------------------------------------------------------------ dynamics


@pytest.fixture(scope="module")
def ik_env():
    # the cube task's objects only: the IK controller is what is tested (its programs compile ~20 % faster)
    return BridgeEnv(EnvConfig(render=False, tasks=("stack_cube",), physics=PhysicsConfig(controller="ik")))


def test_ik_solves_a_reachable_pose(ik_env):
    """Forward kinematics of known joints gives a pose; IK from elsewhere must find a pose within 1 mm / 0.01 rad."""
    m, arm = ik_env.mjx_model, ik_env.arm
    q_true = jnp.array([0.3, -0.2, 0.4, 0.1, 0.9, -0.4])
    data = mjx.make_data(m).replace(qpos=jnp.asarray(ik_env.home_qpos))
    fk = jax.jit(lambda q: mjx.kinematics(m, data.replace(qpos=data.qpos.at[arm.qpos].set(q))))
    d_true = fk(q_true)
    pos, rot = d_true.site_xpos[arm.tcp_site], d_true.site_xmat[arm.tcp_site].reshape(3, 3)
    q0 = jnp.asarray(ik_env.home_qpos)[arm.qpos]
    solve = jax.jit(lambda q0, n: ik.solve(m, data, arm, q0, pos, rot, iterations=n))  # n traced: one program
    q = solve(q0, 20)
    d = fk(q)
    assert float(jnp.linalg.norm(d.site_xpos[arm.tcp_site] - pos)) < 1e-3
    assert float(rotation_error(d.site_xmat[arm.tcp_site].reshape(3, 3), rot)) < 0.01
    assert np.all(np.asarray(q) >= arm.low) and np.all(np.asarray(q) <= arm.high)
    # one iteration from far away does not get there: the test would catch a solver that returns its input
    q1 = solve(q0, 1)
    assert float(jnp.linalg.norm(fk(q1).site_xpos[arm.tcp_site] - pos)) > 1e-3


@pytest.mark.parametrize("controller", ["weld", "ik"])
def test_control_moves_the_tcp_by_the_commanded_delta(controller, env, reset, step, ik_env):
    if controller == "ik":
        env, reset, step = ik_env, jax.jit(ik_env.reset_to), jax.jit(ik_env.step)
    assert env.mj_model.nu == (1 + len(ARM_JOINTS) if controller == "ik" else 1)
    state = reset(jax.random.PRNGKey(0), T.TASK_INDEX["stack_cube"], T.GRID, 0)
    start = np.asarray(state.data.site_xpos[env.tcp_site])
    deltas = [(0.02, 0, 0), (0.02, 0, 0), (0, -0.02, 0), (0, 0, -0.02), (0, 0, -0.02)]
    for d in deltas:
        state = step(state, jnp.array([*d, 0, 0, 0, 1.0]))
    state = step(state, jnp.array([0, 0, 0, 0, 0, 0, 1.0]))  # one still step to settle
    moved = np.asarray(state.data.site_xpos[env.tcp_site]) - start
    np.testing.assert_allclose(moved, np.sum(deltas, 0), atol=0.003)
    rot = state.data.site_xmat[env.tcp_site].reshape(3, 3)
    assert float(rotation_error(rot, top_down(0.0))) < 0.03
    state = step(state, jnp.array([0, 0, 0, 0, 0, 0.2, 1.0]))  # yaw by 0.2 rad about the world z axis
    state = step(state, jnp.array([0, 0, 0, 0, 0, 0.0, 1.0]))
    rot = state.data.site_xmat[env.tcp_site].reshape(3, 3)
    assert float(rotation_error(rot, top_down(0.2))) < 0.03


def test_same_seed_same_states_and_pixels(env, reset, step):
    action = jnp.array([0.01, -0.01, -0.02, 0.0, 0.0, 0.1, -1.0])
    runs = []
    for _ in range(2):
        s = reset(jax.random.PRNGKey(7), T.TASK_INDEX["carrot_on_plate"], T.RANDOM, 0)
        s = step(step(s, action), action)
        runs.append(s)
    np.testing.assert_array_equal(np.asarray(runs[0].data.qpos), np.asarray(runs[1].data.qpos))
    np.testing.assert_array_equal(np.asarray(runs[0].obs["image"]), np.asarray(runs[1].obs["image"]))
    other = step(reset(jax.random.PRNGKey(8), T.TASK_INDEX["carrot_on_plate"], T.RANDOM, 0), action)
    assert not np.array_equal(np.asarray(other.obs["image"]), np.asarray(runs[0].obs["image"]))


def test_non_finite_action_holds_still_inside_the_jit(env, reset, step):
    s = reset(jax.random.PRNGKey(0), T.TASK_INDEX["stack_cube"], T.GRID, 0)
    s2 = step(s, jnp.full(7, jnp.nan, jnp.float32))  # not weakly typed: the compiled step, not a second program
    assert np.isfinite(np.asarray(s2.data.qpos)).all()
    np.testing.assert_allclose(np.asarray(s2.info["target_pos"]), np.asarray(s.info["target_pos"]))


def test_a_diverged_world_is_held_flagged_and_done():
    """Physics that turns non-finite (an MJX contact blow-up) leaves the last finite state, flagged, done, NaN-free."""
    small = BridgeEnv(EnvConfig(image_size=SIZE, tasks=("stack_cube",), render=False))
    blow_up = lambda d: d.replace(qpos=d.qpos.at[-1].set(jnp.nan), qvel=d.qvel * jnp.inf)  # noqa: E731
    small._physics = blow_up  # the substeps' result, faked: no physics program to compile
    state = jax.jit(small.reset_to)(jax.random.PRNGKey(0), T.TASK_INDEX["stack_cube"], T.RANDOM, 0)
    assert not state.info["diverged"] and state.metrics["diverged"] == 0
    held = jax.jit(small.step)(state, jnp.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_array_equal(held.data.qpos, state.data.qpos)
    np.testing.assert_array_equal(held.data.qvel, state.data.qvel)
    assert held.info["diverged"] and held.metrics["diverged"] == 1 and held.done == 1 and held.info["step"] == 1
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree.leaves((held.obs, held.reward, held.metrics)))
    small._physics = lambda d: d  # finite again: the flag stays for the rest of the episode
    again = jax.jit(small.step)(held, jnp.zeros(7).at[6].set(1.0))
    assert again.info["diverged"] and again.done == 1
    np.testing.assert_array_equal(again.data.qpos, state.data.qpos)


def test_per_task_scene_matches_the_full_scene(env, reset, step):
    """A model holding only the cube task's objects places them and moves the arm as the full model does."""
    cube = T.TASK_INDEX["stack_cube"]
    small = BridgeEnv(EnvConfig(image_size=SIZE, tasks=("stack_cube",), render=False))  # poses only: no pixels
    assert small.mj_model.nv == 6 + 2 + 2 * 6 and env.mj_model.nv == 6 + 2 + len(OBJECTS) * 6
    assert small.present.sum() == 2 and not small.present[OBJECT_INDEX["spoon"]]
    action = jnp.array([0.02, 0.01, -0.02, 0.0, 0.0, 0.1, -1.0])
    full_state = step(reset(jax.random.PRNGKey(3), cube, T.RANDOM, 0), action)
    small_state = jax.jit(small.step)(jax.jit(small.reset_to)(jax.random.PRNGKey(3), cube, T.RANDOM, 0), action)
    for name in ("green_cube", "yellow_cube"):
        i = OBJECT_INDEX[name]
        np.testing.assert_allclose(
            small_state.data.xpos[small.object_body[i]], full_state.data.xpos[env.object_body[i]], atol=1e-4
        )
    np.testing.assert_allclose(
        small_state.data.site_xpos[small.tcp_site], full_state.data.site_xpos[env.tcp_site], atol=1e-4
    )
    np.testing.assert_array_equal(small_state.metrics["grasp"], full_state.metrics["grasp"])
    with pytest.raises(ValueError, match="env.tasks: unknown task"):
        EnvConfig(tasks=("stack_cubes",))
