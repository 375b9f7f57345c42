"""The task registry (vipra_jax/registry/tasks.py) is the one source of every task list, and a fifth task is one
entry: registered in a fresh interpreter before anything reads the registry, it reaches the config, the report,
the text probe, the episode plan, the scene, reset, step, the expert and the metrics (native physics)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from evals import report, text_probe
from vipra_jax import config as C
from vipra_jax.envs import expert, scene
from vipra_jax.envs import tasks as T
from vipra_jax.registry import tasks as R

ROOT = Path(__file__).resolve().parents[1]

# The fifth task, the only thing the script adds: a green block onto the plate, from the objects the scene has.
FIFTH = """
import math
from vipra_jax.registry import tasks as R
R.TASKS = R.TASKS + (
    R.TaskSpec(
        "cube_on_plate", "Cube2Plate", 4, "put the green block on the plate",
        ("place the green cube onto the plate", "move the green block to the plate", "set the green cube on the dish"),
        "green_cube", "plate", 60, 0.02, True, R.CornerGrid((-0.16, 0.0), (0.075,), (0.0, math.pi / 2)),
    ),
)
"""

RUN = """
import json
import jax, jax.numpy as jnp, numpy as np
from evals import report, text_probe
from evals.closed_loop import plan_episodes
from vipra_jax import config as C
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig
from vipra_jax.envs.native import NativeEnv
from vipra_jax.envs.rollout import native_expert_rollout
from vipra_jax.envs.scene import TASK_PAIRS, scene_xml

task = T.TASK_INDEX["cube_on_plate"]
cfg = C.override(C.preset("tiny"), {"collect.tasks": ("cube_on_plate",), "eval.tasks": C.SIMPLER_TASKS})
env = BridgeEnv(EnvConfig(image_size=32, render=False, tasks=("cube_on_plate",)))
episodes = jnp.array([0, 5], jnp.int32)
traj = native_expert_rollout(NativeEnv(env, 2, threads=1), jax.random.PRNGKey(0), jnp.full(2, task), episodes, 60)
start = jax.vmap(lambda e: T.sample_layout(jax.random.PRNGKey(1), task, T.GRID, e))(episodes)
print(json.dumps({
    "names": list(C.SIMPLER_TASKS),
    "collect": list(cfg.collect.tasks),
    "label": report.TASK_LABELS.get("cube_on_plate"),
    "paraphrases": text_probe.PARAPHRASES.get("put the green block on the plate"),
    "plan": sorted({s.horizon for s in plan_episodes(["cube_on_plate"], ["grid", "random"], 2, 1)}),
    "pair": ["green_cube", "plate"] in [list(p) for p in TASK_PAIRS],
    "pair_in_xml": 'geom1="green_cube" geom2="plate"' in scene_xml(),
    "objects": list(env.objects),
    "grid": T.GRIDS.shape[0],
    "source_start": np.asarray(start.source_pose).tolist(),
    "success": np.asarray(traj.success)[:, -1].tolist(),
    "grasp": np.asarray(traj.metrics["consecutive_grasp"]).max(1).tolist(),
    "moved_correct": np.asarray(traj.metrics["moved_correct"])[:, -1].tolist(),
    "done": np.asarray(traj.final.done).tolist(),
}))
"""


def test_every_task_list_is_the_registrys():
    names = tuple(t.name for t in R.TASKS)
    assert C.SIMPLER_TASKS == names == tuple(T.TASK_INDEX)
    assert C.CollectConfig().tasks == C.EvalConfig().tasks == names
    assert list(report.TASK_LABELS) == ["stack_cube", "carrot_on_plate", "spoon_on_towel", "eggplant_in_basket"]
    assert report.TASK_LABELS["stack_cube"] == "StackG2Y"
    assert list(text_probe.PARAPHRASES) == [t.instruction for t in R.TASKS]
    assert tuple((t.source, t.target) for t in R.TASKS) == scene.TASK_PAIRS
    assert scene.SPHERE_GRIPPED == ("spoon",) and scene.ROLLING == ("carrot", "eggplant")
    assert expert._ELONGATED.tolist() == [o.name in ("spoon", "carrot", "eggplant") for o in R.OBJECTS]
    assert T.GRIDS.shape == (len(R.TASKS), T.EPISODES_PER_GRID, 6)


def test_a_registry_that_cannot_build_is_refused_naming_the_entry():
    bad_target = R.TaskSpec("x", "X", 9, "do x", (), "spoon", "teapot", 60, 0.02, False, R.TASKS[0].grid)
    with pytest.raises(ValueError, match=r"TASKS x.target: 'teapot' is not in OBJECTS"):
        R.check(R.TASKS + (bad_target,), R.OBJECTS)
    not_graspable = R.TaskSpec("y", "Y", 9, "do y", (), "towel", "plate", 60, 0.02, False, R.TASKS[0].grid)
    with pytest.raises(ValueError, match=r"TASKS y.source: 'towel' is not graspable"):
        R.check(R.TASKS + (not_graspable,), R.OBJECTS)
    with pytest.raises(ValueError, match=r"TASKS names \['spoon_on_towel'\] more than once"):
        R.check(R.TASKS + (R.TASKS[0],), R.OBJECTS)
    blob = R.ObjectSpec("blob", (0.01, 0.01, 0.01), 0.01, (1, 1, 1, 1), True, "sphere")
    with pytest.raises(ValueError, match=r"OBJECTS blob.shape: expected one of"):
        R.check(R.TASKS, R.OBJECTS + (blob,))


def test_a_fifth_task_is_one_registry_entry():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", FIFTH + RUN], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["names"][-1] == "cube_on_plate" and got["names"][:4] == list(C.SIMPLER_TASKS)
    assert got["collect"] == ["cube_on_plate"]  # the config's task validation accepts it
    assert got["label"] == "Cube2Plate" and len(got["paraphrases"]) == 3
    assert got["plan"] == [60]  # its horizon
    assert got["pair"] and got["pair_in_xml"] and got["objects"] == ["plate", "green_cube"]
    assert got["grid"] == 5
    # its grid: SIMPLER's corner pairs around (-0.16, 0) in the robot's frame, the two yaws alternating
    (x0, y0, yaw0), (x5, y5, yaw5) = got["source_start"]
    assert (round(x0, 4), round(y0, 4)) == (0.382, 0.103) and abs(yaw0 - 3.14159) < 1e-4
    assert abs(yaw5 - (3.14159 + 1.5708)) < 1e-3
    # the expert solves it and the metrics see it: grasped, moved, on the plate, the episode done at its horizon
    assert got["success"] == [1.0, 1.0] and got["grasp"] == [1.0, 1.0] and got["moved_correct"] == [1.0, 1.0]
    assert got["done"] == [1.0, 1.0]
