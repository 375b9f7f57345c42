"""The Bridge task registry: every object and every task as one entry of data, the one source of every task list.

A task is a `TaskSpec` in `TASKS`; an object a `ObjectSpec` in `OBJECTS`. Everything that differs between tasks
is a field here: the scene builds each object from its `shape` (`vipra_jax/envs/scene.py`), the expert reads the
grasp and place behaviour of the source and target specs (`envs/expert.py`), the metrics the target's support
surface and the task's tolerances (`envs/metrics.py`), the episode grids come from each task's `grid`
(`envs/tasks.py`), and the config's task names (`config.SIMPLER_TASKS`), the report's column labels
(`evals/report.py`) and the text probe's paraphrases (`evals/text_probe.py`) are read off `TASKS`. Adding a task
is one entry in `TASKS` (and, for an object no task has yet, one in `OBJECTS`): tests/test_task_registry.py
registers a fifth task and runs it through reset, step, the expert and the metrics.

Data only (no numpy, no jax): the config layer reads it too (docs/architecture.md).

Positions are in the robot's frame unless a field says SIMPLER's world frame (docs/sources.md §3; `envs/tasks.py`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

SHAPES = ("box", "capsule", "spoon", "disc", "tray")


@dataclass(frozen=True)
class ObjectSpec:
    """A free object. `half_extents` is the axis-aligned half size in its own frame (SIMPLER's bbox rule).

    shape: how `envs/scene.py` builds it from primitives: `box`; `capsule` (along x, radius half_extents[1], a
      drawn leaf/stem sphere at its -x end); `spoon` (a flat handle and a wider bowl of fixed sizes); `disc` (a
      drawn cylinder of radius half_extents[0], a box of 0.8x its half extents to collide with; its footprint is a
      circle); `tray` (a floor and four walls of 6 mm; a source goes inside, onto the floor).
    graspable: the fingers collide with it (a source); otherwise it only supports.
    elongated: the fingers close across its long (x) axis, so a grasp yaw repeats every pi (else every pi/2).
    rolling: its resting contacts get rolling and torsional friction (a capsule rolls without it).
    pad_spheres: its main geom is gripped through the pads' contact spheres instead of the pad boxes
      (`envs/scene.py`, SPHERE_GRIPPED explains why thin handles need them).
    carry_height: the TCP height (m) the expert carries a source at when this object is the target.
    place_above: extra height (m) above the computed place height when lowering onto this target.
    place_spread: the scale of the expert's per-episode place-point noise on this target.
    support: for a target whose support is not its top face (a tray's floor): (z offset of the support surface
      from the object's centre, its half thickness), as SIMPLER's invisible plane inside the sink basket; None:
      the top face (centre + half_extents[2]).
    """

    name: str
    half_extents: tuple[float, float, float]
    mass: float
    rgba: tuple[float, float, float, float]
    graspable: bool
    shape: str = "box"
    elongated: bool = False
    rolling: bool = False
    pad_spheres: bool = False
    carry_height: float = 0.12
    place_above: float = 0.0
    place_spread: float = 0.5
    support: tuple[float, float] | None = None


@dataclass(frozen=True)
class CornerGrid:
    """SIMPLER's corner layouts in its world frame: the source and target on two corners of a square of
    `half_edge` around `center` (every ordered pair of corners, squares in `half_edges` order), each with every
    source yaw in `yaws`; the target's yaw is 0. Episode id e takes pair (e mod N) // len(yaws), yaw e mod len(yaws)."""

    center: tuple[float, float]
    half_edges: tuple[float, ...]
    yaws: tuple[float, ...]
    robot_xy: tuple[float, float] = (0.147, 0.028)


@dataclass(frozen=True)
class SourceGrid:
    """A fixed target and a grid of source points in SIMPLER's world frame: sources at `source_center` +
    (dx, dy) for dx in `source_dx` (outer) and dy in `source_dy`, each with every yaw in `yaws`; episode e takes
    source e // len(yaws), yaw e mod len(yaws)."""

    source_center: tuple[float, float]
    source_dx: tuple[float, ...]
    source_dy: tuple[float, ...]
    yaws: tuple[float, ...]
    target: tuple[float, float]
    robot_xy: tuple[float, float]


@dataclass(frozen=True)
class TaskSpec:
    """One task. `source` is moved onto `target` (names from `OBJECTS`).

    label: the paper's name of the task (the report's column); report_order: its place among the report's rows.
    paraphrases: held-out wordings of `instruction` (never trained on) for the text probe.
    z_tolerance: SIMPLER's z_flag_required_offset; source_clear_of_table: SIMPLER's contact check (the source must
      rest on the target alone).
    camera: the nominal camera (position, look-at point); None: the scene's (`envs/scene.py`, CAMERA_POS).
    random_jitter: None: the random variants place source and target anywhere in the workspace; (source, target)
      half widths (m): around the grid's first episode instead, the target's yaw kept at 0 (a fixed setup, the sink).
    """

    name: str
    label: str
    report_order: int
    instruction: str
    paraphrases: tuple[str, ...]
    source: str
    target: str
    max_steps: int
    z_tolerance: float
    source_clear_of_table: bool
    grid: CornerGrid | SourceGrid
    camera: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    random_jitter: tuple[float, float] | None = None


# Sizes follow the SIMPLER assets approximately (spoon ~15 cm, carrot ~11 cm, 3 cm cubes, eggplant ~12 cm,
# plate ~18 cm, towel ~20x16 cm, basket ~22x17x8 cm); masses are plausible for the real objects.
# The basket's support is its floor: 4 cm - 1.2 cm below its centre, zero thickness.
OBJECTS: tuple[ObjectSpec, ...] = (
    ObjectSpec(
        "spoon", (0.075, 0.018, 0.008), 0.04, (0.75, 0.75, 0.78, 1), True, "spoon", elongated=True, pad_spheres=True
    ),
    ObjectSpec("towel", (0.10, 0.08, 0.003), 0.08, (0.25, 0.35, 0.75, 1), False),
    ObjectSpec(
        "carrot", (0.056, 0.016, 0.016), 0.05, (0.95, 0.45, 0.08, 1), True, "capsule", elongated=True, rolling=True
    ),
    ObjectSpec("plate", (0.09, 0.09, 0.006), 0.20, (0.92, 0.92, 0.88, 1), False, "disc"),
    ObjectSpec("green_cube", (0.015, 0.015, 0.015), 0.03, (0.10, 0.75, 0.15, 1), True),
    ObjectSpec("yellow_cube", (0.015, 0.015, 0.015), 0.03, (0.95, 0.85, 0.10, 1), False),
    ObjectSpec(
        "eggplant", (0.060, 0.022, 0.022), 0.06, (0.35, 0.12, 0.45, 1), True, "capsule", elongated=True, rolling=True
    ),
    ObjectSpec(
        "basket",
        (0.11, 0.085, 0.04),
        0.30,
        (0.95, 0.80, 0.15, 1),
        False,
        "tray",
        carry_height=0.16,
        place_above=0.03,
        place_spread=1.5,
        support=(-0.028, 0.0),
    ),
)

_TABLE_CENTER = (-0.16, 0.00)  # SIMPLER's Bridge table setups: the corner squares' centre
SINK_ROBOT = (0.127, 0.06)  # the eggplant's sink setup puts the robot here in SIMPLER's world

TASKS: tuple[TaskSpec, ...] = (
    TaskSpec(
        "spoon_on_towel",
        "Spoon2Cloth",
        2,
        "put the spoon on the towel",
        ("place the spoon onto the towel", "move the spoon to the towel", "set the spoon down on the cloth"),
        "spoon",
        "towel",
        60,
        0.02,
        False,
        CornerGrid(_TABLE_CENTER, (0.075,), (0.0, math.pi / 2)),
    ),
    TaskSpec(
        "carrot_on_plate",
        "Carrot2Plate",
        1,
        "put carrot on plate",
        ("place the carrot onto the plate", "move the carrot to the plate", "put the carrot on the dish"),
        "carrot",
        "plate",
        60,
        0.02,
        True,
        CornerGrid(_TABLE_CENTER, (0.075,), (math.pi, -math.pi / 2)),
    ),
    TaskSpec(
        "stack_cube",
        "StackG2Y",
        0,
        "stack the green block on the yellow block",
        (
            "put the green cube on top of the yellow cube",
            "place the green block onto the yellow one",
            "stack green on yellow",
        ),
        "green_cube",
        "yellow_cube",
        60,
        0.02,
        True,
        CornerGrid(_TABLE_CENTER, (0.05, 0.10), (0.0,)),
    ),
    TaskSpec(
        "eggplant_in_basket",
        "Eggplant2Bask",
        3,
        "put eggplant into yellow basket",
        (
            "place the eggplant in the yellow basket",
            "move the eggplant into the basket",
            "drop the aubergine into the yellow basket",
        ),
        "eggplant",
        "basket",
        120,
        0.06,
        False,
        SourceGrid(
            (-0.105, 0.206),
            (-0.01, 0.01),
            (-0.015, -0.005, 0.005, 0.015),
            (0.0, math.pi / 4, -math.pi / 4),
            (-0.125, 0.025),
            SINK_ROBOT,
        ),
        camera=((0.62, -0.38, 0.40), (0.25, -0.05, 0.02)),  # the sink setup has its own camera
        random_jitter=(0.04, 0.02),
    ),
)


def task_names(tasks: tuple[TaskSpec, ...] | None = None) -> tuple[str, ...]:
    """The names of `tasks` (default: the registry's), in registry order."""
    return tuple(t.name for t in (TASKS if tasks is None else tasks))


def check(tasks: tuple[TaskSpec, ...], objects: tuple[ObjectSpec, ...]) -> None:
    """One line naming the entry and field for a registry that cannot build: unknown objects, shapes, duplicates."""
    names = [o.name for o in objects]
    for what, seen in (("OBJECTS", names), ("TASKS", [t.name for t in tasks])):
        dup = sorted({n for n in seen if seen.count(n) > 1})
        if dup:
            raise ValueError(f"task registry: {what} names {dup} more than once")
    for o in objects:
        if o.shape not in SHAPES:
            raise ValueError(f"task registry: OBJECTS {o.name}.shape: expected one of {SHAPES}, got {o.shape!r}")
    for t in tasks:
        for role in ("source", "target"):
            if getattr(t, role) not in names:
                raise ValueError(
                    f"task registry: TASKS {t.name}.{role}: {getattr(t, role)!r} is not in OBJECTS {names}"
                )
        if not next(o for o in objects if o.name == t.source).graspable:
            raise ValueError(f"task registry: TASKS {t.name}.source: {t.source!r} is not graspable")
