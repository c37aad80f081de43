"""MJCF for the tabletop: a table, a Cartesian parallel-jaw gripper, objects and fixtures.

World frame (metres): the table top is the plane z=0 over x in [-0.3, 0.3], y in
[-0.35, 0.35]. The fixed ``agentview`` camera sits at +x looking back at the table, so
in its image "left" is -y, "right" is +y, "front" is +x and "behind" is -x. The gripper
is a body on three slide joints (x, y, z) whose origin is the grasp point between the
fingertips, plus two finger slide joints; all five are driven by position actuators.

Rendering is set up for speed on CPU: no shadows (``shadowsize=0``, lights with
``castshadow=false``) and ``offsamples=0``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

# Colours distinct at 64x64 on the brown table; names are what instructions say.
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.1, 0.1),
    "green": (0.1, 0.7, 0.15),
    "blue": (0.1, 0.25, 0.9),
    "yellow": (0.95, 0.85, 0.1),
    "purple": (0.55, 0.15, 0.75),
    "orange": (1.0, 0.5, 0.0),
    "cyan": (0.1, 0.85, 0.9),
    "white": (0.95, 0.95, 0.95),
    "black": (0.05, 0.05, 0.05),
    "pink": (1.0, 0.45, 0.7),
}
TABLE_RGB = (0.55, 0.4, 0.27)
TABLE_HALF = (0.3, 0.35)
GRIPPER_RANGE = ((-0.28, 0.28), (-0.33, 0.33), (0.012, 0.35))
FINGER_OPEN = 0.04  # finger joint travel: 0 = touching, FINGER_OPEN = fully open
# Half sizes of the graspable shapes: box half-extent, cylinder (radius, half height),
# sphere radius. Every shape has a half height, used by the success predicates.
SHAPES = {"block": (0.022, 0.022, 0.022), "can": (0.02, 0.028), "ball": (0.024,)}
SHAPE_HALF_HEIGHT = {"block": 0.022, "can": 0.028, "ball": 0.024}
FIXTURE_HALF = {"plate": 0.07, "basket": 0.075, "mat": 0.06}
PLATE_TOP = 0.012
BASKET_WALL = 0.05


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """A graspable object with a free joint; ``name`` is its MJCF body name."""

    name: str
    shape: str  # "block" | "can" | "ball"
    colour: str

    @property
    def noun(self) -> str:
        return f"{self.colour} {self.shape}"

    @property
    def half_height(self) -> float:
        return SHAPE_HALF_HEIGHT[self.shape]


@dataclasses.dataclass(frozen=True)
class FixtureSpec:
    """A static fixture: ``plate``, ``basket`` or ``mat`` (a flat target zone)."""

    name: str
    kind: str
    colour: str = "white"


@dataclasses.dataclass(frozen=True)
class Look:
    """Everything about appearance that a perturbation may change; physics ignores it."""

    table_rgb: tuple[float, float, float] = TABLE_RGB
    table_checker: bool = False
    light_diffuse: float = 0.7
    light_dir: tuple[float, float, float] = (-0.3, 0.0, -1.0)
    ambient: float = 0.35
    camera_pos: tuple[float, float, float] = (0.62, 0.0, 0.5)
    camera_target: tuple[float, float, float] = (-0.02, 0.0, 0.0)
    colour_override: tuple[tuple[str, str], ...] = ()  # (object name, colour)


def look_at_xyaxes(pos, target) -> tuple[float, ...]:
    """MuJoCo ``xyaxes`` for a camera at ``pos`` looking at ``target`` (world z up)."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return tuple(float(v) for v in (*right, *up))


def _rgba(rgb, alpha: float = 1.0) -> str:
    return " ".join(f"{c:.3f}" for c in (*rgb, alpha))


def _object_xml(obj: ObjectSpec, colour: str) -> str:
    rgba = _rgba(COLOURS[colour])
    if obj.shape == "block":
        geom = f'type="box" size="{" ".join(str(s) for s in SHAPES["block"])}"'
    elif obj.shape == "can":
        r, h = SHAPES["can"]
        geom = f'type="cylinder" size="{r} {h}"'
    elif obj.shape == "ball":
        geom = f'type="sphere" size="{SHAPES["ball"][0]}"'
    else:
        raise ValueError(f"unknown object shape {obj.shape!r}; expected one of {list(SHAPES)}")
    return (
        f'<body name="{obj.name}" pos="0 0 -1">'
        f'<freejoint name="{obj.name}_joint"/>'
        f'<geom name="{obj.name}_geom" {geom} rgba="{rgba}" mass="0.06" '
        f'friction="1.5 0.02 0.002" condim="4" priority="1"/></body>'
    )


def _fixture_xml(fx: FixtureSpec, pos: tuple[float, float]) -> str:
    x, y = pos
    rgba = _rgba(COLOURS[fx.colour])
    half = FIXTURE_HALF[fx.kind]
    if fx.kind == "plate":
        return (
            f'<body name="{fx.name}" pos="{x} {y} 0"><geom name="{fx.name}_geom" '
            f'type="cylinder" size="{half} {PLATE_TOP / 2}" pos="0 0 {PLATE_TOP / 2}" '
            f'rgba="{rgba}"/></body>'
        )
    if fx.kind == "mat":
        return (
            f'<body name="{fx.name}" pos="{x} {y} 0"><geom name="{fx.name}_geom" type="box" '
            f'size="{half} {half} 0.0008" pos="0 0 0.0008" rgba="{rgba}" '
            f'contype="0" conaffinity="0"/></body>'
        )
    if fx.kind == "basket":
        w, t, h = half, 0.006, BASKET_WALL / 2
        walls = [(w + t, 0, t, w + 2 * t), (-w - t, 0, t, w + 2 * t)]
        walls += [(0, w + t, w, t), (0, -w - t, w, t)]
        geoms = [
            f'<geom name="{fx.name}_floor" type="box" size="{w} {w} 0.003" pos="0 0 0.003" '
            f'rgba="{rgba}"/>'
        ]
        for i, (px, py, sx, sy) in enumerate(walls):
            geoms.append(
                f'<geom name="{fx.name}_wall{i}" type="box" size="{sx} {sy} {h}" '
                f'pos="{px} {py} {h}" rgba="{rgba}"/>'
            )
        return f'<body name="{fx.name}" pos="{x} {y} 0">{"".join(geoms)}</body>'
    raise ValueError(f"unknown fixture kind {fx.kind!r}; expected plate, basket or mat")


def build_mjcf(
    objects: list[ObjectSpec],
    fixtures: list[tuple[FixtureSpec, tuple[float, float]]],
    look: Look = Look(),
    image_size: int = 64,
) -> str:
    """The MJCF string of one scene. Objects start parked; init states place them."""
    colours = dict(look.colour_override)
    tx, ty = TABLE_HALF
    (x0, x1), (y0, y1), (z0, z1) = GRIPPER_RANGE
    d = look.light_diffuse
    table_material = ""
    assets = ""
    if look.table_checker:
        c2 = tuple(min(1.0, c * 0.55) for c in look.table_rgb)
        assets = (
            '<texture name="table_tex" type="2d" builtin="checker" width="64" height="64" '
            f'rgb1="{_rgba(look.table_rgb)[:-6]}" rgb2="{_rgba(c2)[:-6]}"/>'
            '<material name="table_mat" texture="table_tex" texrepeat="6 6"/>'
        )
        table_material = 'material="table_mat"'
    cam_axes = " ".join(f"{v:.5f}" for v in look_at_xyaxes(look.camera_pos, look.camera_target))
    cam_pos = " ".join(f"{v:.4f}" for v in look.camera_pos)
    finger = (
        'type="box" size="0.008 0.006 0.03" rgba="0.25 0.25 0.28 1" '
        'friction="1.5 0.02 0.002" condim="4" priority="1" mass="0.03"'
    )
    size = max(64, int(image_size))
    return f"""
<mujoco model="tabletop">
  <compiler angle="radian"/>
  <option timestep="0.005" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{size}" offheight="{size}"/>
    <headlight ambient="{look.ambient} {look.ambient} {look.ambient}" diffuse="0.2 0.2 0.2"
      specular="0 0 0"/>
  </visual>
  <asset>{assets}</asset>
  <worldbody>
    <light name="top" directional="true" castshadow="false" pos="0 0 1.5"
      dir="{" ".join(str(v) for v in look.light_dir)}" diffuse="{d} {d} {d}"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.75" rgba="0.3 0.3 0.32 1"/>
    <geom name="table" type="box" size="{tx} {ty} 0.02" pos="0 0 -0.02"
      rgba="{_rgba(look.table_rgb)}" {table_material}/>
    <camera name="agentview" pos="{cam_pos}" xyaxes="{cam_axes}" fovy="50"/>
    {"".join(_fixture_xml(fx, pos) for fx, pos in fixtures)}
    {"".join(_object_xml(o, colours.get(o.name, o.colour)) for o in objects)}
    <body name="gripper" pos="0 0 0" gravcomp="1">
      <joint name="gx" type="slide" axis="1 0 0" range="{x0} {x1}" damping="5"/>
      <joint name="gy" type="slide" axis="0 1 0" range="{y0} {y1}" damping="5"/>
      <joint name="gz" type="slide" axis="0 0 1" range="{z0} {z1}" damping="5"/>
      <geom name="palm" type="box" size="0.02 0.07 0.012" pos="0 0 0.062"
        rgba="0.4 0.4 0.45 1" mass="0.3"/>
      <camera name="wrist" pos="0.0 0 0.075" xyaxes="0 -1 0 1 0 0" fovy="75"/>
      <site name="tcp" pos="0 0 0" size="0.004" rgba="1 0 0 0"/>
      <body name="finger_left" pos="0 0.008 0.02" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}"
          damping="2"/>
        <geom name="finger_left_geom" pos="0 0.006 0.0" {finger}/>
      </body>
      <body name="finger_right" pos="0 -0.008 0.02" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}"
          damping="2"/>
        <geom name="finger_right_geom" pos="0 -0.006 0.0" {finger}/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="ax" joint="gx" kp="1500" kv="80" ctrlrange="{x0} {x1}"/>
    <position name="ay" joint="gy" kp="1500" kv="80" ctrlrange="{y0} {y1}"/>
    <position name="az" joint="gz" kp="1500" kv="80" ctrlrange="{z0} {z1}"/>
    <position name="afl" joint="finger_left" kp="300" kv="8" ctrlrange="0 {FINGER_OPEN}"/>
    <position name="afr" joint="finger_right" kp="300" kv="8" ctrlrange="0 {FINGER_OPEN}"/>
  </actuator>
</mujoco>
"""


def quat_identity() -> tuple[float, float, float, float]:
    return (1.0, 0.0, 0.0, 0.0)


def yaw_quat(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))
