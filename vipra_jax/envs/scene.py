"""The Bridge tabletop as one MJCF model: a primitive WidowX 250s, a table and every object of the registry's tasks.

Each object is built from its spec's `shape` (`vipra_jax/registry/tasks.py`). One model structure serves every
task: objects a task does not use are parked on the table far outside the workspace, so one compiled step runs
every task and one batch can hold a whole evaluation.

Robot: kinematic tree, joint axes and ranges, inertials and actuator gains copied from MuJoCo Menagerie's
`trossen_wx250s/wx250s.xml` (BSD-3-Clause, derived from Trossen Robotics' Interbotix URDF); every mesh is replaced by
a primitive (boxes, capsules) so MJX collides it and the ray caster draws it. Fingers open over SIMPLER's range
[0.015, 0.037] m. A `tcp` site sits between the finger pads. The end effector is driven by a mocap body welded to
the gripper (see `vipra_jax/envs/control.py`); the arm joints are passive with damping and gravity compensation.
With `PhysicsConfig(controller="ik")` the weld is left out and position actuators on the arm joints follow joint
targets from differential IK (`vipra_jax/envs/ik.py`); benchmarks/controller_choice.py compares the two.

Contacts: `contype=conaffinity=0` everywhere and explicit `<pair>`s for the contacts that matter, because default
filtering went NaN in MJX and MJX has no cylinder-box collider (docs/sources.md §5). Cylinders are
visual only (the plate); their collision stand-ins are boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vipra_jax.registry import tasks as R
from vipra_jax.registry.tasks import ObjectSpec

TCP_OFFSET = 0.096  # gripper_link -> midpoint of the finger pads, along the gripper's x axis (m)
FINGER_RANGE = (0.015, 0.037)  # left finger slide (m); the right one mirrors it
TABLE_HALF = (0.6, 0.6)

GRIP_CLOSED = 0.014  # closing command (m): 1 mm past the finger joint limit, so a held object stays squeezed
RENDER_GROUPS = (0, 2)  # geom groups the ray caster draws; group 3 holds collision-only stand-ins


OBJECTS = R.OBJECTS  # every object of the registry's tasks, in the model's body order
R.check(R.TASKS, OBJECTS)
OBJECT_NAMES = tuple(o.name for o in OBJECTS)
OBJECT_INDEX = {o.name: i for i, o in enumerate(OBJECTS)}
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
PARK_X = 1.5  # parked objects rest on the (infinite) table plane here, far beyond reach


CAMERA_POS = (0.68, -0.26, 0.38)  # Bridge-like third-person view: in front of the robot, to its right, above
CAMERA_TARGET = (0.26, 0.01, 0.02)
CAMERA_FOVY = 45.0


def _vec(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def lookat_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MJCF `xyaxes` of a camera at `pos` looking at `target` (cameras look along their -z)."""
    pos, target, up = (np.asarray(v, float) for v in (pos, target, up))
    forward = (target - pos) / np.linalg.norm(target - pos)
    x = np.cross(forward, up)
    x /= np.linalg.norm(x)
    return np.concatenate([x, np.cross(x, forward)])


def park_position(index: int) -> np.ndarray:
    """Where object `index` rests when its task does not use it (x = 1.5 m, spread along y)."""
    spec = OBJECTS[index]
    return np.array([PARK_X, -0.9 + 0.26 * index, spec.half_extents[2] + 0.001])


def _object_geoms(o: ObjectSpec) -> str:
    """Geoms of one object body, by its shape; collision geoms are named `<name>` or `<name>_<part>`."""
    c = " ".join(f"{v:g}" for v in o.rgba)
    hx, hy, hz = o.half_extents
    if o.shape == "spoon":  # a flat handle (two flat faces for the pads) + a wider, thicker bowl
        return (
            f'<geom name="{o.name}" type="box" size="0.055 0.008 0.005" pos="-0.02 0 -0.003" rgba="{c}"'
            ' mass="0.025"/>'
            f'<geom name="{o.name}_bowl" type="box" size="0.022 0.018 0.008" pos="0.053 0 0" rgba="{c}"'
            ' mass="0.015"/>'
        )
    if o.shape == "capsule":  # a capsule along x
        r = hy
        tip = (  # leaves / stem: drawn, never collided
            f'<geom type="sphere" size="{0.6 * r:g}" pos="{-hx + 0.3 * r:g} 0 0" rgba="0.2 0.6 0.15 1" group="2"'
            ' contype="0" conaffinity="0" mass="0"/>'
        )
        return (
            f'<geom name="{o.name}" type="capsule" size="{r:g}" fromto="{-(hx - r):g} 0 0 {hx - r:g} 0 0"'
            f' rgba="{c}" mass="{o.mass:g}"/>{tip}'
        )
    if o.shape == "disc":  # round to the eye, a box to the collider
        return (
            f'<geom type="cylinder" size="{hx:g} {hz:g}" rgba="{c}" group="2" contype="0" conaffinity="0" mass="0"/>'
            f'<geom name="{o.name}" type="box" size="{hx * 0.8:g} {hy * 0.8:g} {hz:g}" rgba="{c}" group="3"'
            f' mass="{o.mass:g}"/>'
        )
    if o.shape == "tray":  # floor + four walls
        t = TRAY_WALL
        walls = [
            ("floor", (hx, hy, t), (0, 0, -hz + t)),
            ("wall_px", (t, hy, hz), (hx - t, 0, 0)),
            ("wall_nx", (t, hy, hz), (-hx + t, 0, 0)),
            ("wall_py", (hx, t, hz), (0, hy - t, 0)),
            ("wall_ny", (hx, t, hz), (0, -hy + t, 0)),
        ]
        m = o.mass / len(walls)
        return "".join(
            f'<geom name="{o.name}_{n}" type="box" size="{s[0]:g} {s[1]:g} {s[2]:g}" pos="{p[0]:g} {p[1]:g} {p[2]:g}"'
            f' rgba="{c}" mass="{m:g}"/>'
            for n, s, p in walls
        )
    return f'<geom name="{o.name}" type="box" size="{hx:g} {hy:g} {hz:g}" rgba="{c}" mass="{o.mass:g}"/>'


TRAY_WALL = 0.006  # a tray's wall and floor half thickness (m)
_TRAY_PARTS = ("floor", "wall_px", "wall_nx", "wall_py", "wall_ny")


def object_collision_geoms(name: str) -> tuple[str, ...]:
    shape = OBJECTS[OBJECT_INDEX[name]].shape
    if shape == "spoon":
        return (name, f"{name}_bowl")
    if shape == "tray":
        return tuple(f"{name}_{part}" for part in _TRAY_PARTS)
    return (name,)


def _touches_table(name: str, geom: str) -> bool:
    """A tray's walls never touch the table; its floor does (so does every other collision geom)."""
    return not (OBJECTS[OBJECT_INDEX[name]].shape == "tray" and geom.startswith(f"{name}_wall"))


# Which collision pairs exist besides robot/table contacts: the source-target pairs of the tasks, in task order.
TASK_PAIRS = tuple(dict.fromkeys((t.source, t.target) for t in R.TASKS))

_ARM = """
    <body name="base_link" childclass="wx250s">
      <inertial pos="-0.0380446 0.000613892 0.0193354" quat="0.509292 0.490887 -0.496359 0.503269" mass="0.538736"
                diaginertia="0.00252518 0.00211519 0.000690737"/>
      <geom class="arm" type="box" size="0.055 0.055 0.036" pos="-0.02 0 0.036"/>
      <body name="shoulder_link" pos="0 0 0.072" gravcomp="1">
        <inertial pos="2.23482e-05 4.14609e-05 0.0066287" quat="0.0130352 0.706387 0.012996 0.707586" mass="0.480879"
                  diaginertia="0.000588946 0.000555655 0.000378999"/>
        <joint name="waist" axis="0 0 1" range="-3.14158 3.14158"/>
        <geom class="arm" type="cylinder" size="0.045 0.02" pos="0 0 0.015"/>
        <body name="upper_arm_link" pos="0 0 0.03865" gravcomp="1">
          <inertial pos="0.0171605 2.725e-07 0.191323" quat="0.705539 0.0470667 -0.0470667 0.705539" mass="0.430811"
                    diaginertia="0.00364425 0.003463 0.000399348"/>
          <joint name="shoulder" range="-1.88496 1.98968"/>
          <geom class="arm" type="capsule" size="0.025" fromto="0 0 0 0.04975 0 0.25"/>
          <body name="upper_forearm_link" pos="0.04975 0 0.25" gravcomp="1">
            <inertial pos="0.107963 0.000115876 0" quat="0.000980829 0.707106 -0.000980829 0.707106" mass="0.234589"
                      diaginertia="0.000888 0.000887807 3.97035e-05"/>
            <joint name="elbow" range="-2.14675 1.6057"/>
            <geom class="arm" type="capsule" size="0.022" fromto="0 0 0 0.175 0 0"/>
            <body name="lower_forearm_link" pos="0.175 0 0" gravcomp="1">
              <inertial pos="0.0374395 0.00522252 0" quat="-0.0732511 0.703302 0.0732511 0.703302" mass="0.220991"
                        diaginertia="0.0001834 0.000172527 5.88633e-05"/>
              <joint name="forearm_roll" axis="1 0 0" range="-3.14158 3.14158"/>
              <geom class="arm" type="capsule" size="0.02" fromto="0 0 0 0.075 0 0"/>
              <body name="wrist_link" pos="0.075 0 0" gravcomp="1">
                <inertial pos="0.04236 -1.0663e-05 0.010577" quat="0.608721 0.363497 -0.359175 0.606895" mass="0.084957"
                          diaginertia="3.29057e-05 3.082e-05 2.68343e-05"/>
                <joint name="wrist_angle" axis="0 1 0" range="-1.74533 2.14675"/>
                <geom class="arm" type="capsule" size="0.018" fromto="0 0 0 0.045 0 0"/>
                <body name="gripper_link" pos="0.065 0 0" gravcomp="1">
                  <inertial pos="0.0325296 4.2061e-07 0.0090959" quat="0.546081 0.419626 0.62801 0.362371"
                            mass="0.110084" diaginertia="0.00307592 0.00307326 0.0030332"/>
                  <joint name="wrist_rotate" axis="1 0 0" range="-3.14158 3.14158"/>
                  <geom class="arm" name="palm" type="box" size="0.02 0.045 0.018" pos="0.035 0 0"/>
                  <site name="tcp" pos="{tcp} 0 0" size="0.004" group="4"/>
                  <body name="left_finger_link" pos="0.066 0 0" gravcomp="1">
                    <inertial pos="0.013816 0 0" quat="0.705384 0.705384 -0.0493271 -0.0493271" mass="0.016246"
                              diaginertia="4.79509e-06 3.7467e-06 1.48651e-06"/>
                    <joint name="left_finger" type="slide" range="{f0} {f1}" armature="{fa}"/>
                    <geom class="finger" name="left_pad" type="box" size="0.022 0.005 0.014" pos="0.03 -0.004 0"/>
{left_spheres}
                  </body>
                  <body name="right_finger_link" pos="0.066 0 0" gravcomp="1">
                    <inertial pos="0.013816 0 0" quat="0.705384 0.705384 0.0493271 0.0493271" mass="0.016246"
                              diaginertia="4.79509e-06 3.7467e-06 1.48651e-06"/>
                    <joint name="right_finger" type="slide" range="-{f1} -{f0}" armature="{fa}"/>
                    <geom class="finger" name="right_pad" type="box" size="0.022 0.005 0.014" pos="0.03 0.004 0"/>
{right_spheres}
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


CONTROLLERS = ("weld", "ik")


@dataclass(frozen=True)
class PhysicsConfig:
    timestep: float = 0.005
    iterations: int = 4
    ls_iterations: int = 8
    solver: str = "Newton"
    cone: str = "pyramidal"
    finger_kp: float = 1000.0
    finger_armature: float = 0.1
    # "weld": a mocap target welded to the gripper, arm joints passive; "ik": differential IK onto position
    # actuators on the arm joints (`vipra_jax/envs/ik.py`), kp `arm_kp`. Both keep gravcomp on the arm bodies.
    controller: str = "weld"
    arm_kp: float = 100.0

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"physics.controller: expected one of {CONTROLLERS}, got {self.controller!r}")


# Thin boxes the pads grip through contact spheres instead of the pad box. MJX's box-box test keeps a single contact
# when its separating axis is an edge pair, which a slightly tilted 1 cm handle between two pads can give; the handle
# then pivots about that point. Two spheres per pad, 2 cm apart along the pad's width and flush with its inner face,
# always give two contacts a side (sphere-box is exact in MJX) and are cheaper than box-box.
SPHERE_GRIPPED = tuple(o.name for o in OBJECTS if o.pad_spheres)  # the main geom of each (`ObjectSpec.pad_spheres`)
# The sphere contacts are stiffer and harder than MuJoCo's default (solref 0.02, solimp 0.9 0.95): soft friction lets
# a light object creep in the grip under sustained load; with impedance near 1 the regulariser that allows it
# shrinks. Only these pairs: on the box pads (carrot, cubes) the same setting made MJX unstable (NaN, 0 % cube stack).
# Spoon grid, 24 episodes (benchmarks/RESULTS.md): box pads + default contacts 79 %, spheres alone 17 %, box pads +
# these contacts 71 %, spheres + these contacts 100 %.
GRIP_CONTACT = 'solref="0.01 1" solimp="0.99 0.999 0.001"'
PAD_SPHERE_RADIUS = 0.004
PAD_SPHERE_DEPTH = 0.019  # below the TCP along the approach axis: the middle of a flat object lying on the table
PAD_SPHERE_SPREAD = 0.010  # +- along the pad's width


def pad_spheres(side: str) -> list[str]:
    """Names of a finger's contact spheres (`side` is "left" or "right")."""
    return [f"{side}_pad_sphere{k}" for k in range(2)]


def _pad_sphere_xml(side: str) -> str:
    sign = -1.0 if side == "left" else 1.0  # the left pad's inner face looks towards -y of its finger
    y = sign * (0.009 - PAD_SPHERE_RADIUS)  # the sphere's surface touches the pad's inner face plane (|y| = 9 mm)
    x = TCP_OFFSET - 0.066 + PAD_SPHERE_DEPTH
    return "\n".join(
        f'                    <geom name="{name}" type="sphere" size="{PAD_SPHERE_RADIUS}" pos="{x:.4f} {y:.4f} {z}"'
        f' group="3" contype="0" conaffinity="0" density="0"/>'
        for name, z in zip(pad_spheres(side), (-PAD_SPHERE_SPREAD, PAD_SPHERE_SPREAD), strict=True)
    )


def _pairs(objects: tuple[ObjectSpec, ...]) -> list[str]:
    pads = ("left_pad", "right_pad")
    out = []
    names = {o.name for o in objects}
    graspable_geoms = [g for o in objects if o.graspable for g in object_collision_geoms(o.name)]
    grip = 'condim="3" friction="1.5 1.5 0.01 0.001 0.001"'
    for pad in pads:
        out += [f'<pair geom1="{pad}" geom2="{g}" {grip}/>' for g in graspable_geoms if g not in SPHERE_GRIPPED]
        out.append(f'<pair geom1="{pad}" geom2="table"/>')
    for g in [g for g in graspable_geoms if g in SPHERE_GRIPPED]:
        out += [
            f'<pair geom1="{s}" geom2="{g}" {grip} {GRIP_CONTACT}/>'
            for side in ("left", "right")
            for s in pad_spheres(side)
        ]
    out += [f'<pair geom1="palm" geom2="{g}"/>' for g in graspable_geoms]
    for o in objects:
        for g in object_collision_geoms(o.name):
            if _touches_table(o.name, g):
                out.append(f'<pair geom1="{g}" geom2="table" {_rolling(o.name)}/>')
    for src, tgt in [p for p in TASK_PAIRS if set(p) <= names]:
        out += [
            f'<pair geom1="{a}" geom2="{b}" {_rolling(src)}/>'
            for a in object_collision_geoms(src)
            for b in object_collision_geoms(tgt)
        ]
    return out


# Capsules (carrot, eggplant) roll without rolling friction: released onto the plate, a carrot rolled off it and on
# across the (infinite) table plane. condim 6 adds rolling and torsional friction on their resting contacts.
ROLLING = tuple(o.name for o in OBJECTS if o.rolling)
ROLLING_FRICTION = "1 1 0.005 0.003 0.003"  # slide, slide, torsion (m), roll, roll (m)


def _rolling(name: str) -> str:
    return f'condim="6" friction="{ROLLING_FRICTION}"' if name in ROLLING else ""


def scene_xml(physics: PhysicsConfig = PhysicsConfig(), objects: tuple[str, ...] | None = None) -> str:
    """The MJCF of the Bridge scene (robot at the origin facing +x, table top at z = 0).

    `objects` keeps only those objects (a per-task scene, for measuring the one-model design against it); the
    environment itself always uses the full scene.
    """
    arm = _ARM.format(
        tcp=TCP_OFFSET,
        f0=FINGER_RANGE[0],
        f1=FINGER_RANGE[1],
        fa=physics.finger_armature,
        left_spheres=_pad_sphere_xml("left"),
        right_spheres=_pad_sphere_xml("right"),
    )
    kept = tuple(o for o in OBJECTS if objects is None or o.name in objects)
    bodies = "\n".join(
        f'    <body name="{o.name}" pos="{_vec(park_position(OBJECT_INDEX[o.name]))}">'
        f'<freejoint name="{o.name}"/>{_object_geoms(o)}</body>'
        for o in kept
    )
    camera_axes = _vec(lookat_xyaxes(CAMERA_POS, CAMERA_TARGET))
    f0, f1 = FINGER_RANGE
    pairs = "\n    ".join(_pairs(kept))
    if physics.controller == "weld":
        weld = (
            f'<weld name="ee_weld" body1="target" body2="gripper_link" relpose="{-TCP_OFFSET} 0 0 1 0 0 0"'
            ' solref="0.02 1"/>'
        )
        arm_actuators = ""
    else:  # position actuators in the order of ARM_JOINTS, after the gripper (ctrl[0] stays the gripper)
        weld = ""
        arm_actuators = "\n    ".join(
            f'<position name="{j}" joint="{j}" kp="{physics.arm_kp}" dampratio="1" inheritrange="1"'
            ' forcerange="-35 35"/>'
            for j in ARM_JOINTS
        )
    return f"""<mujoco model="vipra_bridge">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{physics.timestep}" integrator="implicitfast" solver="{physics.solver}" cone="{physics.cone}"
          iterations="{physics.iterations}" ls_iterations="{physics.ls_iterations}"/>
  <default>
    <geom contype="0" conaffinity="0" friction="1 0.005 0.0001"/>
    <default class="wx250s">
      <joint axis="0 1 0" frictionloss="0.1" armature="0.1" damping="2"/>
      <default class="arm"><geom rgba="0.12 0.12 0.13 1" density="0" group="2"/></default>
      <default class="finger"><geom rgba="0.22 0.22 0.24 1" density="0" group="2"/></default>
    </default>
  </default>
  <worldbody>
    <geom name="table" type="plane" size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.01" pos="0.25 0 0"
          rgba="0.55 0.42 0.3 1"/>
    <camera name="3rd_view" pos="{_vec(CAMERA_POS)}" xyaxes="{camera_axes}" fovy="{CAMERA_FOVY}"/>
    <body name="target" mocap="true" pos="0.25 0 0.2"/>
{arm}
{bodies}
  </worldbody>
  <contact>
    {pairs}
  </contact>
  <equality>
    <joint joint1="left_finger" joint2="right_finger" polycoef="0 -1 0 0 0"/>
    {weld}
  </equality>
  <actuator>
    <position name="gripper" joint="left_finger" kp="{physics.finger_kp}" dampratio="1"
              ctrlrange="{GRIP_CLOSED} {f1 + 0.001}" forcerange="-60 60"/>
    {arm_actuators}
  </actuator>
</mujoco>"""
