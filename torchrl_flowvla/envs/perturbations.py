"""Perturbation probes in the spirit of LIBERO-Plus and LIBERO-Pro.

Each probe is a named option of :func:`torchrl_flowvla.envs.make_env` and changes one
thing only:

========================  ==========================================================
``camera_shift``          the agentview camera pose (the wrist view is unchanged)
``lighting``              light intensity, direction and ambient (no pose changes)
``table_texture``         the table's colour and a checker texture
``object_colour``         swaps the colours of the target (obj0) and obj1; goals stay
                          on the same bodies and the instruction names each of them by
                          its new colour ("the red block" -> "the blue block")
``distractor``            adds one object the task never mentions, at a free spot (clear
                          of every object, fixture and the mat)
``init_noise``            object positions drawn with 3x the task's noise
``paraphrase``            the instruction, reworded
``swap_positions``        swaps the positions of the target (obj0) and obj1
``changed_task``          a new goal and instruction for the same scene and states, one
                          the original task's behaviour does not achieve
``layout_shuffle``        object suite only: a fresh permutation of the six
                          ``OBJECT_SLOTS`` on every init state, with +-2 cm noise
                          (LIBERO-Pro's Position perturbation; exactly the layouts of
                          suite version 1)
========================  ==========================================================

The robustness study runs :data:`ROBUSTNESS_PROBES` by default (all but
``layout_shuffle``, which applies to one suite and is set beside LIBERO-Pro on its own).

The spatial suite's two blocks are identical, so ``object_colour`` and
``swap_positions`` would change nothing there; they raise a ``ValueError`` instead
(:func:`check_perturbation` says so before any env is built).

``varied`` (:data:`VARIED`) is the distribution-shift set (the LIBERO-Plus analog): each
episode gets its own seeded, fixed combination of camera shift, lighting, table texture, a
distractor and init noise, each at a mild strength (:func:`make_varied_variant`).
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

from torchrl_flowvla.envs import scene as sc
from torchrl_flowvla.envs.suites import (
    OBJECT_SLOTS_V1_NOISE,
    TaskSpec,
    in_zone,
    init_state_seed,
    layout_is_crowded,
    make_init_states,
)

PERTURBATIONS = (
    "camera_shift",
    "lighting",
    "table_texture",
    "object_colour",
    "distractor",
    "init_noise",
    "paraphrase",
    "swap_positions",
    "changed_task",
    "layout_shuffle",
)
#: the probes the robustness study runs unless told otherwise (every scene-wide probe)
ROBUSTNESS_PROBES = tuple(p for p in PERTURBATIONS if p != "layout_shuffle")
#: the distribution-shift mode: a seeded mild combination per episode
VARIED = "varied"
#: the factors ``varied`` combines
VARIED_FACTORS = ("camera_shift", "lighting", "table_texture", "distractor", "init_noise")
DISTRACTOR = sc.ObjectSpec("distractor", "can", "pink")
LIGHT_DIR = (0.5, 0.6, -0.8)  # the lighting probe's light direction
#: init-state streams: evaluation states, and the disjoint stream demonstrations start from
INIT_SETS = {"eval": "", "demo": "demo"}


def init_state_salt(init_set: str) -> str:
    if init_set not in INIT_SETS:
        raise ValueError(f"init_set must be one of {sorted(INIT_SETS)}, got {init_set!r}")
    return INIT_SETS[init_set]


@dataclasses.dataclass(frozen=True)
class Variant:
    """What a probe hands the env: the task, its goals, instruction, look and states."""

    spec: TaskSpec
    goals: tuple
    instruction: str
    look: sc.Look
    init_states: np.ndarray


def make_variant(
    spec: TaskSpec,
    perturbation: str | None = None,
    n_init_states: int = 50,
    init_set: str = "eval",
):
    """The task as the env should build it under ``perturbation`` (None: unperturbed).

    ``init_set`` picks the init-state stream: ``"eval"`` (the evaluation protocol's states)
    or ``"demo"`` (a disjoint stream the demonstrations start from).
    """
    salt = init_state_salt(init_set)
    base = Variant(
        spec,
        spec.goals,
        spec.instruction,
        sc.Look(),
        make_init_states(spec, n_init_states, salt=salt),
    )
    if perturbation is None:
        return base
    check_perturbation(spec, perturbation)
    if perturbation == VARIED:
        raise ValueError("the varied mode is per episode: use make_varied_variant")
    look = sc.Look()
    if perturbation == "camera_shift":
        cam = np.asarray(look.camera_pos) + (-0.04, 0.1, -0.06)
        tgt = np.asarray(look.camera_target) + (0.0, 0.03, 0.0)
        return dataclasses.replace(
            base, look=dataclasses.replace(look, camera_pos=tuple(cam), camera_target=tuple(tgt))
        )
    if perturbation == "lighting":
        return dataclasses.replace(
            base,
            look=dataclasses.replace(look, light_diffuse=0.35, light_dir=LIGHT_DIR, ambient=0.15),
        )
    if perturbation == "table_texture":
        return dataclasses.replace(
            base, look=dataclasses.replace(look, table_rgb=(0.72, 0.72, 0.68), table_checker=True)
        )
    if perturbation == "object_colour":
        a, b = spec.objects[0], spec.objects[1]
        return dataclasses.replace(
            base,
            instruction=recolour_instruction(spec.instruction, a, b),
            look=dataclasses.replace(
                look, colour_override=((a.name, b.colour), (b.name, a.colour))
            ),
        )
    if perturbation == "paraphrase":
        return dataclasses.replace(base, instruction=spec.paraphrase)
    if perturbation == "changed_task":
        instruction, goals = spec.alternate
        return dataclasses.replace(base, instruction=instruction, goals=goals)
    if perturbation == "init_noise":
        return dataclasses.replace(
            base,
            init_states=make_init_states(spec, n_init_states, noise=3 * spec.noise, salt=salt),
        )
    if perturbation == "layout_shuffle":  # version 1's sampler on this task's objects
        shuffled = dataclasses.replace(spec, shuffle_slots=True, noise=OBJECT_SLOTS_V1_NOISE)
        return dataclasses.replace(
            base, init_states=make_init_states(shuffled, n_init_states, salt=salt)
        )
    if perturbation == "swap_positions":
        states = base.init_states.copy()
        states[:, 0:2], states[:, 4:6] = base.init_states[:, 4:6], base.init_states[:, 0:2]
        return dataclasses.replace(base, init_states=states)
    # distractor: one more object at a seeded free spot, the task's objects untouched
    states = add_distractor(spec, base.init_states)
    spec = dataclasses.replace(spec, objects=(*spec.objects, DISTRACTOR))
    return dataclasses.replace(base, spec=spec, init_states=states)


def check_perturbation(spec: TaskSpec, perturbation: str | None) -> None:
    """Raises ``ValueError`` if ``perturbation`` is unknown or cannot apply to ``spec``
    (cheap: builds nothing)."""
    if perturbation is None or perturbation == VARIED:
        return
    if perturbation not in PERTURBATIONS:
        raise ValueError(
            f"unknown perturbation {perturbation!r}; expected one of {PERTURBATIONS} or {VARIED!r}"
        )
    if perturbation == "layout_shuffle" and spec.suite != "object":
        raise ValueError(
            f"perturbation 'layout_shuffle' is defined for the object suite only (it permutes "
            f"OBJECT_SLOTS), not for {spec.name}"
        )
    twins = spec.objects[0].colour == spec.objects[1].colour and (
        spec.objects[0].shape == spec.objects[1].shape
    )
    if twins and perturbation in ("object_colour", "swap_positions"):
        raise ValueError(
            f"perturbation {perturbation!r} is not defined for {spec.name}: its target and "
            "obj1 are identical, so it would change nothing"
        )


def varied_factors(spec: TaskSpec, init_index: int) -> dict[str, float]:
    """The ``varied`` mode's draw for one episode: each factor of :data:`VARIED_FACTORS`
    present with probability 1/2 (at least one), at a strength in [0.3, 0.7] of its probe's;
    seeded by (suite, task, init index), so it is fixed."""
    rng = np.random.default_rng(init_state_seed(spec.suite, spec.index, f"varied{init_index}"))
    present = rng.random(len(VARIED_FACTORS)) < 0.5
    if not present.any():
        present[rng.integers(len(VARIED_FACTORS))] = True
    strengths = rng.uniform(0.3, 0.7, len(VARIED_FACTORS))
    return {f: float(a) for f, a, p in zip(VARIED_FACTORS, strengths, present, strict=True) if p}


def make_varied_variant(
    spec: TaskSpec, init_index: int, n_init_states: int = 50, init_set: str = "eval"
) -> Variant:
    """The task under episode ``init_index``'s mild combination (:func:`varied_factors`):
    the probes' changes scaled by each factor's strength (a blend toward the default look;
    init noise ``1 + 2a`` times the task's; the distractor as the probe places it)."""
    factors = varied_factors(spec, init_index)
    salt = init_state_salt(init_set)
    look = sc.Look()
    changes = {}
    if "camera_shift" in factors:
        a = factors["camera_shift"]
        changes["camera_pos"] = tuple(
            np.asarray(look.camera_pos) + a * np.array((-0.04, 0.1, -0.06))
        )
        changes["camera_target"] = tuple(
            np.asarray(look.camera_target) + a * np.array((0, 0.03, 0))
        )
    if "lighting" in factors:
        a = factors["lighting"]
        changes["light_diffuse"] = (1 - a) * look.light_diffuse + a * 0.35
        changes["light_dir"] = tuple(
            (1 - a) * np.asarray(look.light_dir) + a * np.asarray(LIGHT_DIR)
        )
        changes["ambient"] = (1 - a) * look.ambient + a * 0.15
    if "table_texture" in factors:
        a = factors["table_texture"]
        changes["table_rgb"] = tuple(
            (1 - a) * np.asarray(look.table_rgb) + a * np.asarray((0.72, 0.72, 0.68))
        )
        changes["table_checker"] = a >= 0.5
    noise = spec.noise * (1 + 2 * factors.get("init_noise", 0.0))
    states = make_init_states(spec, n_init_states, noise=noise, salt=salt)
    if "distractor" in factors:
        states = add_distractor(spec, states)
        spec = dataclasses.replace(spec, objects=(*spec.objects, DISTRACTOR))
    return Variant(spec, spec.goals, spec.instruction, dataclasses.replace(look, **changes), states)


def recolour_instruction(text: str, a: sc.ObjectSpec, b: sc.ObjectSpec) -> str:
    """``text`` after ``a`` and ``b`` swap colours: each is named by its NEW colour, so the
    instruction still names the bodies the goals are on (e.g. "the red block" -> "the blue
    block" when the red block is painted blue)."""
    new = {a.noun: f"{b.colour} {a.shape}", b.noun: f"{a.colour} {b.shape}"}
    pattern = re.compile("|".join(re.escape(k) for k in sorted(new, key=len, reverse=True)))
    return pattern.sub(lambda m: new[m.group(0)], text)


def add_distractor(spec: TaskSpec, states: np.ndarray) -> np.ndarray:
    """Append (x, y, z, yaw) of :data:`DISTRACTOR` to each state, away from everything."""
    rng = np.random.default_rng(init_state_seed(spec.suite, spec.index, "distractor"))
    probe = dataclasses.replace(spec, objects=(*spec.objects, DISTRACTOR))
    n = len(spec.objects)
    out = []
    for state in states:
        xy = state[: n * 4].reshape(n, 4)[:, :2]
        for _ in range(10_000):
            cand = rng.uniform((-0.2, -0.27), (0.2, 0.27))
            if not layout_is_crowded(np.vstack([xy, cand]), probe) and not in_zone(cand, spec):
                break
        else:
            raise RuntimeError(f"no free spot for a distractor in {spec.name}")
        row = np.array([*cand, DISTRACTOR.half_height + 0.0005, 0.0])
        out.append(np.concatenate([state[: n * 4], row, state[n * 4 :]]))
    return np.stack(out)
