"""Success predicates over privileged state: a subgoal's pose (where the object is) and
its contact (a placed object resting on its support, released by the gripper)."""

from __future__ import annotations

import numpy as np

from torchrl_flowvla.envs import scene as sc
from torchrl_flowvla.envs.suites import Subgoal, TaskSpec

__all__ = [
    "object_pose",
    "SETTLE_STEPS",
    "PLACE_KINDS",
    "GRIPPER_GEOMS",
    "support_geoms",
    "contact_pairs",
    "subgoal_pose_done",
    "subgoal_released",
    "subgoal_done",
]


# ------------------------------------------------------------------ success predicates
def _body_id(physics, name: str) -> int:
    cache = physics.__dict__.setdefault("_flowvla_body_ids", {})
    if name not in cache:
        cache[name] = physics.model.name2id(name, "body")
    return cache[name]


def object_pose(physics, name: str) -> np.ndarray:
    """World position ``[3]`` of body ``name`` (privileged state)."""
    return physics.data.xpos[_body_id(physics, name)].copy()


#: control steps a placement must hold (object resting on its support, released) to count
SETTLE_STEPS = 3
#: subgoal kinds that mean "placed": the object must touch its support and not the gripper
PLACE_KINDS = ("on", "in", "stack", "zone", "push")
GRIPPER_GEOMS = ("finger_left_geom", "finger_right_geom", "palm")


def _geom_ids(physics, names: tuple[str, ...]) -> frozenset[int]:
    cache = physics.__dict__.setdefault("_flowvla_geom_ids", {})
    if names not in cache:
        cache[names] = frozenset(int(physics.model.name2id(n, "geom")) for n in names)
    return cache[names]


def support_geoms(spec: TaskSpec, goal: Subgoal) -> tuple[str, ...]:
    """Names of the geoms a placed object must touch: the plate, the basket (floor or walls),
    the object below (stack) or the table (the mat is a zone painted on it, with no collision)."""
    if goal.kind == "stack":
        return (f"{goal.ref}_geom",)
    fx, _ = spec.fixture(goal.ref)
    if fx.kind == "plate":
        return (f"{fx.name}_geom",)
    if fx.kind == "basket":
        return (f"{fx.name}_floor", *(f"{fx.name}_wall{i}" for i in range(4)))
    return ("table",)


def contact_pairs(physics) -> set[frozenset[int]]:
    """The geom-id pairs in contact now (``physics.data.contact[:ncon]``)."""
    con = physics.data.contact
    n = int(physics.data.ncon)
    return {frozenset((int(a), int(b))) for a, b in zip(con.geom1[:n], con.geom2[:n], strict=True)}


def _touches(pairs: set[frozenset[int]], geom: int, others: frozenset[int]) -> bool:
    """Whether ``geom`` is in contact with any geom of ``others`` (``geom`` not among them)."""
    return any(geom in pair and not pair.isdisjoint(others) for pair in pairs)


def subgoal_pose_done(physics, spec: TaskSpec, goal: Subgoal) -> bool:
    """The pose part of a subgoal: where the object is, from privileged state."""
    obj = spec.object(goal.obj)
    p = object_pose(physics, goal.obj)
    bottom = p[2] - obj.half_height
    if goal.kind == "lift":
        return bool(bottom > 0.1)
    if goal.kind == "stack":
        ref = spec.object(goal.ref)
        q = object_pose(physics, goal.ref)
        dz = p[2] - q[2] - obj.half_height - ref.half_height
        return bool(np.linalg.norm(p[:2] - q[:2]) < 0.022 and -0.008 < dz < 0.012)
    fx, pos = spec.fixture(goal.ref)
    d = p[:2] - np.asarray(pos)
    half = sc.FIXTURE_HALF[fx.kind]
    if goal.kind == "on":
        return bool(np.linalg.norm(d) < half - 0.01 and -0.006 < bottom - sc.PLATE_TOP < 0.012)
    if goal.kind == "in":
        return bool(np.all(np.abs(d) < half - 0.004) and bottom < 0.03)
    if goal.kind in ("zone", "push"):
        return bool(np.all(np.abs(d) < half - 0.008) and bottom < 0.01)
    raise ValueError(f"unknown subgoal kind {goal.kind!r}")


def subgoal_released(physics, spec: TaskSpec, goal: Subgoal, pairs) -> bool:
    """The contact part of a subgoal: a place-type object (:data:`PLACE_KINDS`) touches its
    support and no part of the gripper, as LIBERO's contact predicates check; other kinds pass."""
    if goal.kind not in PLACE_KINDS:
        return True
    (obj_id,) = _geom_ids(physics, (f"{goal.obj}_geom",))
    support = _geom_ids(physics, support_geoms(spec, goal))
    gripper = _geom_ids(physics, GRIPPER_GEOMS)
    return _touches(pairs, obj_id, support) and not _touches(pairs, obj_id, gripper)


def subgoal_done(physics, spec: TaskSpec, goal: Subgoal) -> bool:
    """One subgoal now: its pose, then (place-type) support contact and release."""
    return subgoal_pose_done(physics, spec, goal) and subgoal_released(
        physics, spec, goal, contact_pairs(physics)
    )
