"""The four LIBERO-style suites (spatial, object, goal, long), 10 tasks each, as data.

A task is its scene's objects and fixtures, a nominal layout with its noise, an
instruction (and a paraphrase), and a list of subgoals whose conjunction is success
(:mod:`torchrl_flowvla.envs.predicates` judges them; :mod:`torchrl_flowvla.envs.task` turns
a task into a dm_control ``base.Task``). Also the seeded initial states of each task.

Positions are in the world frame of :mod:`torchrl_flowvla.envs.scene` ("left" is -y and
"front" is +x, as seen from the ``agentview`` camera).
"""

from __future__ import annotations

import dataclasses
import functools
import zlib

import numpy as np

from torchrl_flowvla.envs import scene as sc

__all__ = [
    "SUITES",
    "SUITE_VERSION",
    "SUITE_VERSIONS",
    "TASKS_PER_SUITE",
    "STEP_LIMITS",
    "CONTROL_SUBSTEPS",
    "MAX_DELTA",
    "N_INIT_STATES",
    "GRIPPER_START",
    "STATE_DIM",
    "ACTION_DIM",
    "Subgoal",
    "TaskSpec",
    "PLATE",
    "BASKET",
    "MAT",
    "OBJECT_CATALOGUE",
    "OBJECT_SLOTS",
    "OBJECT_SLOTS_V1_NOISE",
    "check_suite_version",
    "resolve_suite_version",
    "tasks_alt_text",
    "suite_tasks",
    "get_task",
    "in_zone",
    "layout_is_crowded",
    "init_state_seed",
    "make_init_states",
]


SUITES = ("spatial", "object", "goal", "long")
#: the benchmark's versions. 1: the object suite permutes its objects over six slots on every
#: init state (LIBERO-Pro's Position perturbation; every result committed before version 2
#: names it). 2: the object suite as LIBERO-Object builds it, one fixed layout per task; the
#: other three suites are the same in both (docs/tabletop.md, "The suites against LIBERO").
SUITE_VERSIONS = (1, 2)
SUITE_VERSION = 2  # what new demos, runs and evaluations use unless they name another
TASKS_PER_SUITE = 10
STEP_LIMITS = {"spatial": 180, "object": 200, "goal": 200, "long": 380}
CONTROL_SUBSTEPS = 10  # x 0.005 s physics steps: 20 Hz control
MAX_DELTA = 0.02  # metres per control step at |action| = 1
N_INIT_STATES = 50
GRIPPER_START = (-0.12, 0.0, 0.22)
STATE_DIM = 8  # gripper xyz, two finger openings, gripper xyz velocity
ACTION_DIM = 4  # gripper xyz delta in [-1, 1] (x MAX_DELTA), gripper command (-1 open, +1 close)


@dataclasses.dataclass(frozen=True)
class Subgoal:
    """One predicate: ``kind`` in on | in | stack | zone | push | lift. ``ref`` names a
    fixture (on, in, zone, push) or an object (stack); lift has none. ``zone`` and
    ``push`` share a predicate (object resting in the mat); the expert picks-and-places
    for one and pushes for the other."""

    kind: str
    obj: str
    ref: str | None = None
    slot: float = 0.0  # lateral offset (m) where the expert releases, for shared fixtures


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    suite: str
    index: int
    instruction: str
    paraphrase: str
    objects: tuple[sc.ObjectSpec, ...]
    fixtures: tuple[tuple[sc.FixtureSpec, tuple[float, float]], ...]
    layout: tuple[tuple[float, float], ...]  # nominal xy per object
    goals: tuple[Subgoal, ...]
    noise: float = 0.015  # uniform xy noise (m) per object in the init states
    shuffle_slots: bool = False  # object suite: objects take a random permutation of slots
    alternate: tuple[str, tuple[Subgoal, ...]] | None = None  # the changed-task probe

    @property
    def name(self) -> str:
        return f"{self.suite}/{self.index}"

    @property
    def step_limit(self) -> int:
        return STEP_LIMITS[self.suite]

    def object(self, name: str) -> sc.ObjectSpec:
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(f"task {self.name} has no object {name!r}")

    def fixture(self, name: str) -> tuple[sc.FixtureSpec, tuple[float, float]]:
        for fx, pos in self.fixtures:
            if fx.name == name:
                return fx, pos
        raise KeyError(f"task {self.name} has no fixture {name!r}")


# ----------------------------------------------------------------------------- suites
def _obj(i: int, colour: str, shape: str) -> sc.ObjectSpec:
    return sc.ObjectSpec(f"obj{i}", shape, colour)


PLATE = sc.FixtureSpec("plate", "plate", "white")
BASKET = sc.FixtureSpec("basket", "basket", "white")
MAT = sc.FixtureSpec("mat", "mat", "green")


def _spatial() -> list[TaskSpec]:
    """Two identical black blocks; the instruction locates the target (obj0) by relation."""
    twins = (_obj(0, "black", "block"), _obj(1, "black", "block"))
    rows = [  # relation, paraphrase, plate, target, twin, extra fixtures
        (
            "left of the plate",
            "to the plate's left",
            (0.02, 0.0),
            (0.02, -0.15),
            (0.02, 0.15),
            [(BASKET, (-0.12, -0.2))],
        ),
        (
            "right of the plate",
            "to the plate's right",
            (0.0, 0.04),
            (0.0, 0.19),
            (0.0, -0.11),
            [(MAT, (0.13, -0.2))],
        ),
        (
            "in front of the plate",
            "nearer to the camera than the plate",
            (-0.02, 0.1),
            (0.13, 0.1),
            (-0.15, 0.1),
            [(BASKET, (0.02, -0.17))],
        ),
        (
            "behind the plate",
            "on the far side of the plate",
            (0.03, -0.08),
            (-0.12, -0.08),
            (0.16, -0.08),
            [(MAT, (0.05, 0.17))],
        ),
        (
            "next to the basket",
            "beside the basket",
            (-0.06, -0.19),
            (0.12, 0.2),
            (0.12, -0.02),
            [(BASKET, (-0.05, 0.2))],
        ),
        (
            "on the green mat",
            "sitting on the green mat",
            (-0.07, 0.14),
            (0.11, -0.15),
            (0.11, 0.05),
            [(MAT, (0.11, -0.15))],
        ),
        (
            "between the plate and the basket",
            "in the middle of the plate and the basket",
            (0.04, -0.19),
            (0.04, 0.0),
            (0.17, -0.19),
            [(BASKET, (0.04, 0.19))],
        ),
        (
            "at the front of the table",
            "closest to the camera",
            (-0.02, -0.15),
            (0.17, 0.06),
            (-0.06, 0.12),
            [(MAT, (-0.1, 0.2))],
        ),
        (
            "farthest from the plate",
            "furthest away from the plate",
            (0.05, -0.2),
            (0.05, 0.21),
            (0.05, -0.04),
            [(BASKET, (-0.12, 0.06))],
        ),
        (
            "closest to the plate",
            "nearest the plate",
            (-0.05, 0.15),
            (-0.05, 0.02),
            (0.13, -0.16),
            [(MAT, (-0.1, -0.17))],
        ),
    ]
    tasks = []
    for i, (rel, para, plate, target, twin, extra) in enumerate(rows):
        tasks.append(
            TaskSpec(
                "spatial",
                i,
                f"pick up the black block {rel} and place it on the plate",
                f"grab the black block {para} and put it onto the plate",
                twins,
                ((PLATE, plate), *extra),
                (target, twin),
                (Subgoal("on", "obj0", "plate"),),
                alternate=(
                    f"pick up the black block that is not {rel} and place it on the plate",
                    (Subgoal("on", "obj1", "plate"),),
                ),
            )
        )
    return tasks


OBJECT_CATALOGUE = (
    ("red", "block"),
    ("green", "can"),
    ("blue", "ball"),
    ("yellow", "block"),
    ("purple", "can"),
    ("orange", "ball"),
    ("cyan", "block"),
    ("white", "can"),
    ("pink", "ball"),
    ("black", "block"),
)
OBJECT_SLOTS = ((0.13, 0.0), (0.13, 0.16), (0.0, 0.06), (0.0, 0.21), (-0.14, 0.13), (0.15, -0.19))
OBJECT_SLOTS_V1_NOISE = 0.02  # version 1's per-object noise over its shuffled slots


def _object_suite(version: int) -> list[TaskSpec]:
    """Varied objects; 'put the {object} in the basket'.

    Version 2 (LIBERO-Object's construction): each task has one fixed layout over the four
    spots ``OBJECT_SLOTS[:4]``, shared by all tasks; only which object stands where
    changes. The target stands at one of two places (spot 0 for even tasks; for odd tasks
    it trades places with the third object, so spot 2), with uniform noise of +-1 cm per
    object (LIBERO's regions leave 0-1.9 cm). Version 1 drew a fresh permutation of all six
    slots on every init state, with +-2 cm (the ``layout_shuffle`` probe keeps it).
    """
    tasks = []
    for k in range(TASKS_PER_SUITE):
        n = len(OBJECT_CATALOGUE)
        picks = [k, (k + 1) % n, (k + 3) % n, (k + 6) % n]
        objs = tuple(_obj(i, *OBJECT_CATALOGUE[j]) for i, j in enumerate(picks))
        noun, other = objs[0].noun, objs[1].noun
        layout = OBJECT_SLOTS[:4]
        if version >= 2 and k % 2 == 1:
            layout = (layout[2], layout[1], layout[0], layout[3])
        tasks.append(
            TaskSpec(
                "object",
                k,
                f"put the {noun} in the basket",
                f"place the {noun} into the basket",
                objs,
                ((BASKET, (-0.03, -0.17)),),
                layout,
                (Subgoal("in", "obj0", "basket"),),
                noise=OBJECT_SLOTS_V1_NOISE if version == 1 else 0.01,
                shuffle_slots=version == 1,
                alternate=(f"put the {other} in the basket", (Subgoal("in", "obj1", "basket"),)),
            )
        )
    return tasks


def _goal_suite() -> list[TaskSpec]:
    """One fixed layout, ten goals: place, stack, push, lift."""
    objs = (_obj(0, "red", "block"), _obj(1, "blue", "block"), _obj(2, "yellow", "block"))
    fixtures = ((PLATE, (-0.11, -0.19)), (BASKET, (0.1, -0.2)), (MAT, (0.14, 0.19)))
    layout = ((0.02, 0.0), (-0.12, 0.08), (-0.04, 0.19))
    rows = [
        (
            "put the red block on the plate",
            "place the red block onto the plate",
            (Subgoal("on", "obj0", "plate"),),
        ),
        (
            "put the red block in the basket",
            "drop the red block into the basket",
            (Subgoal("in", "obj0", "basket"),),
        ),
        (
            "put the blue block on the plate",
            "place the blue block onto the plate",
            (Subgoal("on", "obj1", "plate"),),
        ),
        (
            "put the blue block in the basket",
            "drop the blue block into the basket",
            (Subgoal("in", "obj1", "basket"),),
        ),
        (
            "stack the red block on the blue block",
            "put the red block on top of the blue block",
            (Subgoal("stack", "obj0", "obj1"),),
        ),
        (
            "stack the blue block on the red block",
            "put the blue block on top of the red block",
            (Subgoal("stack", "obj1", "obj0"),),
        ),
        (
            "push the yellow block onto the green mat",
            "slide the yellow block onto the green mat",
            (Subgoal("push", "obj2", "mat"),),
        ),
        (
            "put the red block on the green mat",
            "place the red block onto the green mat",
            (Subgoal("zone", "obj0", "mat"),),
        ),
        ("lift the blue block", "pick the blue block up", (Subgoal("lift", "obj1"),)),
        (
            "put the yellow block in the basket",
            "drop the yellow block into the basket",
            (Subgoal("in", "obj2", "basket"),),
        ),
    ]
    tasks = []
    for i, (instr, para, goals) in enumerate(rows):
        alt = rows[(i + 1) % len(rows)]
        tasks.append(
            TaskSpec(
                "goal",
                i,
                instr,
                para,
                objs,
                fixtures,
                layout,
                goals,
                noise=0.01,
                alternate=(alt[0], alt[2]),
            )
        )
    return tasks


def _long_suite() -> list[TaskSpec]:
    """Two subgoals chained in one instruction; success needs both at the end."""
    fixtures = ((PLATE, (-0.11, -0.19)), (BASKET, (0.1, -0.2)), (MAT, (0.14, 0.19)))
    layout = ((0.02, 0.0), (-0.12, 0.08), (-0.04, 0.19), (0.14, 0.04))
    palettes = [
        (("red", "block"), ("blue", "block"), ("green", "can"), ("orange", "ball")),
        (("yellow", "block"), ("red", "block"), ("purple", "can"), ("cyan", "ball")),
        (("blue", "can"), ("orange", "ball"), ("red", "block"), ("white", "block")),
    ]

    def objs(p: int):
        return tuple(_obj(i, *palettes[p][i]) for i in range(4))

    def n(p: int, i: int) -> str:
        return f"{palettes[p][i][0]} {palettes[p][i][1]}"

    rows = [  # palette, [(kind, obj, ref, slot)] x2, verb phrases
        (
            0,
            [("in", 0, "basket", -0.035), ("in", 1, "basket", 0.035)],
            "put the {0} in the basket and then put the {1} in the basket",
        ),
        (
            0,
            [("on", 0, "plate", 0.0), ("in", 1, "basket", 0.0)],
            "put the {0} on the plate and then put the {1} in the basket",
        ),
        (
            0,
            [("stack", 0, 1, 0.0), ("in", 2, "basket", 0.0)],
            "stack the {0} on the {1} and then put the {2} in the basket",
        ),
        (
            0,
            [("in", 3, "basket", 0.0), ("on", 2, "plate", 0.0)],
            "put the {3} in the basket and then put the {2} on the plate",
        ),
        (
            1,
            [("on", 0, "plate", 0.0), ("push", 2, "mat", 0.0)],
            "put the {0} on the plate and then push the {2} onto the green mat",
        ),
        (
            1,
            [("on", 0, "plate", -0.03), ("on", 1, "plate", 0.03)],
            "put the {0} on the plate and then put the {1} on the plate",
        ),
        (
            1,
            [("stack", 1, 0, 0.0), ("in", 3, "basket", 0.0)],
            "stack the {1} on the {0} and then put the {3} in the basket",
        ),
        (
            2,
            [("on", 0, "plate", 0.0), ("in", 3, "basket", 0.0)],
            "put the {0} on the plate and then put the {3} in the basket",
        ),
        (
            2,
            [("zone", 3, "mat", 0.0), ("stack", 2, 3, 0.0)],
            "put the {3} on the green mat and then stack the {2} on it",
        ),
        (
            2,
            [("on", 1, "plate", 0.0), ("in", 2, "basket", 0.0)],
            "put the {1} on the plate and then put the {2} in the basket",
        ),
    ]
    tasks = []
    for i, (p, goals, text) in enumerate(rows):
        names = [n(p, j) for j in range(4)]
        subgoals = tuple(
            Subgoal(kind, f"obj{o}", f"obj{ref}" if isinstance(ref, int) else ref, slot)
            for kind, o, ref, slot in goals
        )
        instr = text.format(*names)
        para = instr.replace("put the", "place the").replace(" and then ", ", then ")
        alternate = _long_alternate(names, subgoals)
        tasks.append(
            TaskSpec(
                "long",
                i,
                instr,
                para,
                objs(p),
                fixtures,
                layout,
                subgoals,
                alternate=alternate,
            )
        )
    return tasks


def _long_alternate(names: list[str], goals: tuple[Subgoal, ...]) -> tuple[str, tuple[Subgoal]]:
    """The long suite's changed task: move an object the original task never touches, so the
    original behaviour cannot succeed on it (its first subgoal would: the episode ends there)."""
    used = {g.obj for g in goals} | {g.ref for g in goals if g.kind == "stack"}
    free = next(f"obj{i}" for i in range(len(names)) if f"obj{i}" not in used)
    uses_plate = any(g.ref == "plate" for g in goals)
    goal = Subgoal("in", free, "basket") if uses_plate else Subgoal("on", free, "plate")
    return tasks_alt_text(names, goal), (goal,)


def tasks_alt_text(names: list[str], goal: Subgoal) -> str:
    """Instruction of a single subgoal (the long suite's changed-task probe)."""
    obj = names[int(goal.obj[3:])]
    if goal.kind == "stack":
        return f"stack the {obj} on the {names[int(goal.ref[3:])]}"
    if goal.kind == "push":
        return f"push the {obj} onto the green mat"
    where = {"in": "in the basket", "on": "on the plate", "zone": "on the green mat"}
    return f"put the {obj} {where[goal.kind]}"


def check_suite_version(version) -> int:
    """``version`` as an int of :data:`SUITE_VERSIONS`, or a ``ValueError`` naming it."""
    if isinstance(version, bool) or version not in SUITE_VERSIONS:
        raise ValueError(f"suite_version must be one of {SUITE_VERSIONS}, got {version!r}")
    return int(version)


def resolve_suite_version(*choices) -> int:
    """The first of ``choices`` that is not None (each checked), else :data:`SUITE_VERSION`:
    an evaluation's own version, then its demos', then the default."""
    for choice in choices:
        if choice is not None:
            return check_suite_version(choice)
    return SUITE_VERSION


@functools.cache
def _suite_tasks(suite: str, version: int) -> tuple[TaskSpec, ...]:
    builders = {
        "spatial": _spatial,
        "object": functools.partial(_object_suite, version),
        "goal": _goal_suite,
        "long": _long_suite,
    }
    if suite not in builders:
        raise ValueError(f"unknown suite {suite!r}; expected one of {SUITES}")
    return tuple(builders[suite]())


def suite_tasks(suite: str, version: int = SUITE_VERSION) -> tuple[TaskSpec, ...]:
    """The ten tasks of ``suite`` at benchmark ``version`` (:data:`SUITE_VERSIONS`)."""
    return _suite_tasks(suite, check_suite_version(version))


def get_task(suite: str, task: int, version: int = SUITE_VERSION) -> TaskSpec:
    tasks = suite_tasks(suite, version)
    if not isinstance(task, int) or not 0 <= task < len(tasks):
        raise ValueError(
            f"task must be an int in [0, {len(tasks)}) for suite {suite!r}, got {task!r}"
        )
    return tasks[task]


# ---------------------------------------------------------------------- initial states
def in_zone(xy: np.ndarray, spec: TaskSpec, margin: float = 0.03) -> bool:
    """Whether a point is within ``margin`` of a zone fixture (the green mat, a goal region)."""
    for fx, pos in spec.fixtures:
        if fx.kind == "mat":
            if np.all(np.abs(np.asarray(xy) - np.asarray(pos)) < sc.FIXTURE_HALF["mat"] + margin):
                return True
    return False


def layout_is_crowded(xy: np.ndarray, spec: TaskSpec, nominal: np.ndarray | None = None) -> bool:
    """Reject layouts where objects overlap or an open finger (which reaches 0.06 m to
    either side in y, 0.008 m in x) would land on a neighbour or a basket wall, or where an
    object whose ``nominal`` spot is off the mat lands on it (a goal region)."""
    for i in range(len(xy)):
        if nominal is not None and not in_zone(nominal[i], spec) and in_zone(xy[i], spec):
            return True
        for j in range(i + 1, len(xy)):
            d = np.abs(xy[i] - xy[j])
            if np.linalg.norm(d) < 0.075 or (d[0] < 0.05 and d[1] < 0.1):
                return True
        for fx, pos in spec.fixtures:
            d = np.abs(xy[i] - np.asarray(pos))
            if fx.kind == "plate" and np.linalg.norm(d) < sc.FIXTURE_HALF["plate"] + 0.035:
                return True
            if fx.kind == "basket" and d[0] < 0.087 + 0.04 and d[1] < 0.087 + 0.075:
                return True
    return False


def init_state_seed(suite: str, task: int, salt: str = "") -> int:
    """A stable seed per task (crc32, not Python's salted hash)."""
    return zlib.crc32(f"tabletop/{suite}/{task}/{salt}".encode())


def make_init_states(
    spec: TaskSpec, n: int = N_INIT_STATES, noise: float | None = None, salt: str = ""
) -> np.ndarray:
    """``[n, n_objects * 4 + 3]`` float64: (x, y, z, yaw) per object, then the gripper xyz.

    Seeded per task, so index i is the same state for every policy and every run.
    ``noise`` overrides the task's xy noise (the init-noise probe); positions come from
    their own random stream, so a larger noise leaves yaw and the gripper start as they
    were.
    """
    rng = np.random.default_rng(init_state_seed(spec.suite, spec.index, salt))
    pose_rng = np.random.default_rng(init_state_seed(spec.suite, spec.index, salt + "/pose"))
    noise = spec.noise if noise is None else float(noise)
    states = []
    attempts = 0
    while len(states) < n:
        attempts += 1
        if attempts > 200 * n:
            raise RuntimeError(
                f"task {spec.name}: could not sample {n} valid layouts "
                f"with noise {noise} (too crowded)"
            )
        layout = np.asarray(spec.layout, dtype=float)
        if spec.shuffle_slots:
            order = rng.permutation(len(OBJECT_SLOTS))[: len(spec.objects)]
            layout = np.asarray(OBJECT_SLOTS)[order]
        xy = layout + rng.uniform(-noise, noise, size=layout.shape)
        if layout_is_crowded(xy, spec, nominal=layout) or np.any(np.abs(xy) > (0.22, 0.29)):
            continue
        yaw = pose_rng.uniform(-0.3, 0.3, size=len(spec.objects))
        grip = np.asarray(GRIPPER_START) + pose_rng.uniform(-0.03, 0.03, size=3) * (1, 1, 0.5)
        z = [o.half_height + 0.0005 for o in spec.objects]
        rows = np.column_stack([xy, z, yaw]).reshape(-1)
        states.append(np.concatenate([rows, grip]))
    return np.stack(states)
