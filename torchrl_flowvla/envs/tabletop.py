"""``TabletopEnv``: a TorchRL env over the dm_control tabletop tasks, in LiberoEnv's schema.

Keys (exactly those of :class:`torchrl.envs.libs.libero.LiberoEnv`):
``("observation", "image")`` uint8 ``[3, S, S]`` (``camera``), ``("observation",
"wrist_image")`` uint8 ``[3, S, S]`` (``wrist_camera``, omitted when None),
``("observation", "state")`` float32 ``[8]`` (gripper proprioception only),
``language_instruction`` (str), ``success`` bool ``[1]``; reward is the binary success,
episodes terminate on success and truncate at the step limit.

With ``expert=True`` the env also emits ``("expert", "action")`` (the scripted expert's
action for the current state), ``("expert", "task_id")`` and ``("expert",
"init_index")``; these are for demo collection and are not part of LiberoEnv's schema.

With ``jobs=`` (an :class:`~torchrl_flowvla.envs.jobs.EpisodeQueue`) every reset claims the
next ``(suite, task, init_index)`` job, so parallel workers share one job list and each
episode starts from exactly its job's init state. The env then emits ``("episode",
"task_id")``, ``("episode", "init_index")`` and ``("episode", "job")`` (the job's index in
the queue), outside LiberoEnv's schema. Once the queue is empty an env idles: it returns
its last observation with ``("episode", "job") = -1`` and truncates after one step,
without stepping the physics or rendering.

Rendering reuses one ``mujoco.Renderer`` per env (dm_control's ``physics.render``
rebuilds its scene on every call).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from torchrl_flowvla.envs import suites as T
from torchrl_flowvla.envs.experts import ScriptedExpert
from torchrl_flowvla.envs.jobs import EpisodeQueue
from torchrl_flowvla.envs.perturbations import (
    VARIED,
    init_state_salt,
    make_variant,
    make_varied_variant,
)
from torchrl_flowvla.envs.rendering import make_renderer, release_gl_context
from torchrl_flowvla.envs.task import TabletopTask, make_control_env, make_physics

CAMERAS = ("agentview", "wrist")
INIT_STATE_MODES = ("cycle", "fixed", "random")


def task_id(suite: str, task: int) -> int:
    """A global task id in [0, 40): suite-major."""
    return T.SUITES.index(suite) * T.TASKS_PER_SUITE + int(task)


def expert_episode_seed(suite: str, task: int, init_index: int, expert_seed: int = 0) -> int:
    """The scripted expert's seed for one episode: stable across runs and processes."""
    return zlib.crc32(f"{suite}/{int(task)}/{int(init_index)}/{int(expert_seed)}".encode())


class TabletopEnv(EnvBase):
    """One tabletop task (or a schedule of (suite, task, init_index) jobs, one per episode).

    Args:
        suite, task: which task (``suite`` in spatial | object | goal | long, ``task`` in
            [0, 10)).

    Keyword Args:
        image_size: square render size S (pixels).
        camera: camera for ``("observation", "image")``.
        wrist_camera: camera for ``("observation", "wrist_image")``; None drops the key.
        max_steps: truncation horizon; defaults to the suite's step limit.
        init_state_mode: ``"cycle"`` (episode k uses state (init_state_index + k) mod N),
            ``"fixed"`` (always ``init_state_index``) or ``"random"`` (a state drawn per
            episode from a generator seeded with 0: every env draws the same sequence until
            ``env.set_seed(seed)`` is called; a ``ParallelEnv.set_seed(seed)`` gives worker i
            ``seed + i``).
        init_state_index: the first (cycle) or only (fixed) init state.
        n_init_states: size of the task's seeded init-state list (>= 50 for LIBERO's
            protocol).
        init_set: ``"eval"`` (the evaluation states, default) or ``"demo"``: a disjoint seeded
            stream that the demonstrations start from, so no demo starts where an evaluation
            episode does.
        suite_version: the benchmark version of the tasks (:data:`~torchrl_flowvla.envs.
            suites.SUITE_VERSIONS`; 1 permutes the object suite's layouts, 2 is
            LIBERO-Object's fixed layout per task).
        perturbation: a probe name from :data:`~torchrl_flowvla.envs.PERTURBATIONS`, or
            ``"varied"``: each episode's own seeded mild combination of camera shift,
            lighting, table texture, distractor and init noise (the scene is rebuilt at
            each reset; :func:`~torchrl_flowvla.envs.perturbations.make_varied_variant`).
        expert: emit the scripted expert's action under ``("expert", "action")``.
        expert_seed: seeds the expert's randomness (mixed with task and init index).
        action_noise: DART's noise injection: the executed action is the given one plus
            Gaussian noise of this std (clipped to the action bounds), drawn from a
            generator seeded per episode like the expert, so a rerun injects the same
            noise; the closed-loop expert then recovers from the perturbed states. 0: off.
        schedule: a list of (suite, task, init_index) jobs run one per episode, in order
            (after the last, episodes repeat it with ``("expert", "init_index") = -1``).
            Overrides suite, task and the init-state mode. Used by the demo writer.
        jobs: an :class:`~torchrl_flowvla.envs.jobs.EpisodeQueue` to claim one job per
            episode from (the evaluator's mode). Overrides suite, task and the init-state
            mode; suite and task may then be None (the first job's task is loaded).
        release_render_context: release the renderer's EGL context after each frame, so
            the env may render from any thread (a Ray actor builds it on one thread and
            steps it on another; a context current in one thread fails in the next, and a
            second renderer in the same process draws garbage). Costs about 0.2 ms a frame.
        render_every: render the cameras only for the reset observation and after every
            ``render_every``-th step: the observations a policy that replans every
            ``render_every`` steps reads (TorchRL's ``MultiStepActorWrapper`` queries on the
            reset observation and then once its ``render_every`` actions are spent). The
            other steps repeat the last frames; physics, state and success are untouched.
            Jobs that ``jobs`` marks ``every_frame`` (recorded videos) render every step.
            None (default): every step.
        step_count: emit ``step_count`` ``[1]`` int64, the actions executed in this episode so
            far (what TorchRL's ``StepCounter`` writes): for a caller that executes several
            actions in one TorchRL step (``MultiAction``), where a ``StepCounter`` after it
            would count chunks.
        device: device of the output tensordicts.
    """

    def __init__(
        self,
        suite: str | None = None,
        task: int | None = None,
        *,
        image_size: int = 64,
        camera: str = "agentview",
        wrist_camera: str | None = "wrist",
        max_steps: int | None = None,
        init_state_mode: str = "cycle",
        init_state_index: int = 0,
        n_init_states: int = T.N_INIT_STATES,
        init_set: str = "eval",
        suite_version: int = T.SUITE_VERSION,
        perturbation: str | None = None,
        expert: bool = False,
        expert_seed: int = 0,
        action_noise: float = 0.0,
        schedule: Sequence[tuple[str, int, int]] | None = None,
        jobs: EpisodeQueue | None = None,
        release_render_context: bool = False,
        render_every: int | None = None,
        step_count: bool = False,
        device: torch.device | str = "cpu",
    ):
        super().__init__(device=device, batch_size=torch.Size([]))
        if jobs is not None and schedule is not None:
            raise ValueError("give a schedule (demo writer) or jobs (evaluator), not both")
        if jobs is not None and (suite is None or task is None):
            first = jobs.peek()
            if first is None:
                raise ValueError(f"the episode queue at {jobs.root} holds no jobs")
            suite, task = first[:2]
        if schedule is not None:
            schedule = [(str(s), int(t), int(i)) for s, t, i in schedule]
            if not schedule:
                raise ValueError("schedule must list at least one (suite, task, init) job")
            suite, task = schedule[0][:2]
        if suite is None or task is None:
            raise TypeError("TabletopEnv needs suite and task (or a schedule)")
        self.suite_version = T.check_suite_version(suite_version)
        T.get_task(suite, task, self.suite_version)  # validates both
        for name, cam in (("camera", camera), ("wrist_camera", wrist_camera)):
            if cam is not None and cam not in CAMERAS:
                raise ValueError(f"{name} must be one of {CAMERAS}, got {cam!r}")
        if init_state_mode not in INIT_STATE_MODES:
            raise ValueError(
                f"init_state_mode must be one of {INIT_STATE_MODES}, got {init_state_mode!r}"
            )
        if not isinstance(image_size, int) or not 16 <= image_size <= 1024:
            raise ValueError(f"image_size must be an int in [16, 1024], got {image_size!r}")
        if n_init_states < 1:
            raise ValueError(f"n_init_states must be >= 1, got {n_init_states}")
        if not 0 <= init_state_index < n_init_states:
            raise ValueError(
                f"init_state_index must be in [0, {n_init_states}), got {init_state_index}"
            )
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if render_every is not None and (
            isinstance(render_every, bool) or not isinstance(render_every, int) or render_every < 1
        ):
            raise ValueError(f"render_every must be None or an int >= 1, got {render_every!r}")
        self.render_every = render_every
        self.step_count = bool(step_count)
        self._every_frame = True  # this episode renders every step
        self._frames: dict[str, torch.Tensor] = {}
        self.image_size = image_size
        self.camera, self.wrist_camera = camera, wrist_camera
        self.init_state_mode, self.init_state_index = init_state_mode, init_state_index
        self.n_init_states = n_init_states
        init_state_salt(init_set)  # validates it
        self.init_set = init_set
        self.perturbation = perturbation
        self.expert_enabled, self.expert_seed = expert, expert_seed
        if (
            not isinstance(action_noise, int | float)
            or isinstance(action_noise, bool)
            or not (0.0 <= float(action_noise) < 1.0)
        ):
            raise ValueError(f"action_noise must be a number in [0, 1), got {action_noise!r}")
        self.action_noise = float(action_noise)
        self._noise_rng = np.random.default_rng(0)
        self.schedule = schedule
        self.jobs = jobs
        self._job = -1
        self._last_obs: TensorDict | None = None
        self._max_steps_arg = max_steps
        self._episode = 0
        self._rng = np.random.default_rng(0)
        self._renderer: mujoco.Renderer | None = None
        self.release_render_context = bool(release_render_context)
        self._load(suite, task)
        self._make_specs()

    # -- task loading ------------------------------------------------------------------
    def _load(self, suite: str, task: int, init_index: int = 0) -> None:
        spec = T.get_task(suite, task, self.suite_version)
        if self.perturbation == VARIED:
            variant = make_varied_variant(spec, init_index, self.n_init_states, self.init_set)
        else:
            variant = make_variant(spec, self.perturbation, self.n_init_states, self.init_set)
        self.suite, self.task_index = suite, task
        self.spec, self.goals = variant.spec, variant.goals
        self.instruction = variant.instruction
        self.init_states = variant.init_states
        self.max_steps = self._max_steps_arg or spec.step_limit
        self.physics = make_physics(variant.spec, variant.look, self.image_size)
        self.dm_task = TabletopTask(variant.spec, variant.goals)
        self.dm_env = make_control_env(self.physics, self.dm_task)
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = make_renderer(self.physics.model.ptr, self.image_size, self.image_size)
        self.expert = ScriptedExpert(variant.spec, variant.goals) if self.expert_enabled else None

    def _make_specs(self) -> None:
        s = self.image_size
        image = Unbounded(shape=(3, s, s), dtype=torch.uint8, device=self.device)
        observation = Composite(
            image=image,
            state=Unbounded(shape=(T.STATE_DIM,), dtype=torch.float32, device=self.device),
            shape=(),
        )
        if self.wrist_camera is not None:
            observation["wrist_image"] = image.clone()
        self.observation_spec = Composite(
            observation=observation,
            language_instruction=NonTensor(
                shape=(), example_data=self.instruction, device=self.device
            ),
            success=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            shape=(),
        )
        if self.expert_enabled:
            self.observation_spec["expert"] = Composite(
                action=Unbounded(shape=(T.ACTION_DIM,), dtype=torch.float32, device=self.device),
                task_id=Unbounded(shape=(1,), dtype=torch.int64, device=self.device),
                init_index=Unbounded(shape=(1,), dtype=torch.int64, device=self.device),
                shape=(),
            )
        if self.step_count:
            self.observation_spec["step_count"] = Unbounded(
                shape=(1,), dtype=torch.int64, device=self.device
            )
        if self.jobs is not None:
            self.observation_spec["episode"] = Composite(
                task_id=Unbounded(shape=(1,), dtype=torch.int64, device=self.device),
                init_index=Unbounded(shape=(1,), dtype=torch.int64, device=self.device),
                job=Unbounded(shape=(1,), dtype=torch.int64, device=self.device),
                shape=(),
            )
        self.action_spec = Bounded(
            low=-1.0, high=1.0, shape=(T.ACTION_DIM,), dtype=torch.float32, device=self.device
        )
        self.reward_spec = Bounded(low=0.0, high=1.0, shape=(1,), device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            terminated=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            truncated=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            shape=(),
        )

    # -- rendering and observations ----------------------------------------------------
    def render(self, camera: str) -> np.ndarray:
        """``[S, S, 3]`` uint8 frame of ``camera``, from the one reused renderer."""
        self._renderer.update_scene(self.physics.data.ptr, camera=camera)
        frame = self._renderer.render()
        if self.release_render_context:
            release_gl_context()
        return frame

    def _image(self, camera: str) -> torch.Tensor:
        """``camera``'s ``[3, S, S]`` frame: rendered, or the last one repeated on a step no
        policy reads (``render_every``)."""
        skip = (
            not self._every_frame
            and self._elapsed % self.render_every != 0
            and camera in self._frames
        )
        if not skip:
            frame = torch.from_numpy(self.render(camera)).permute(2, 0, 1).contiguous()
            self._frames[camera] = frame
        return self._frames[camera]

    def _observe(self, time_step) -> TensorDict:
        """The output tensordict from the dm_control ``TimeStep`` plus the rendered frames.

        Built with ``TensorDict._new_unsafe``: every entry is made here with the spec's
        shape and dtype, so the per-entry validation of the public constructor is skipped
        (it was a measurable share of the per-step overhead)."""
        unsafe = TensorDict._new_unsafe
        obs = {
            "image": self._image(self.camera),
            "state": torch.as_tensor(time_step.observation["state"], dtype=torch.float32),
        }
        if self.wrist_camera is not None:
            obs["wrist_image"] = self._image(self.wrist_camera)
        out = {
            "observation": unsafe(obs, batch_size=_SCALAR, device=_CPU),
            "language_instruction": NonTensorData(
                self.instruction, batch_size=_SCALAR, device=_CPU
            ),
            "success": torch.as_tensor(time_step.observation["success"]),
        }
        if self.expert is not None:
            action = self.expert.act(self.physics)
            out["expert"] = TensorDict(
                {
                    "action": torch.as_tensor(action, dtype=torch.float32),
                    "task_id": torch.tensor([task_id(self.suite, self.task_index)]),
                    "init_index": torch.tensor([self._init_index]),
                },
                batch_size=_SCALAR,
                device=_CPU,
            )
        if self.jobs is not None:
            out["episode"] = unsafe(
                {
                    "task_id": torch.tensor([task_id(self.suite, self.task_index)]),
                    "init_index": torch.tensor([self._init_index]),
                    "job": torch.tensor([self._job]),
                },
                batch_size=_SCALAR,
                device=_CPU,
            )
        if self.step_count:
            out["step_count"] = torch.tensor([self._elapsed])
        td = unsafe(out, batch_size=_SCALAR, device=_CPU)
        return td if self.device == _CPU else td.to(self.device)

    # -- EnvBase API ---------------------------------------------------------------------
    def _next_init_index(self) -> int:
        if self.jobs is not None:
            claimed = self.jobs.claim()
            if claimed is None:
                self._job = -1
                return 0
            self._job, (suite, task, index) = claimed
            if (suite, task) != (self.suite, self.task_index):
                self._load(suite, task)
            return index
        if self.schedule is not None:
            k = min(self._episode, len(self.schedule) - 1)
            suite, task, index = self.schedule[k]
            if (suite, task) != (self.suite, self.task_index):
                self._load(suite, task)
            return index if self._episode < len(self.schedule) else -1
        if self.init_state_mode == "fixed":
            return self.init_state_index
        if self.init_state_mode == "cycle":
            return (self.init_state_index + self._episode) % self.n_init_states
        return int(self._rng.integers(self.n_init_states))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._init_index = self._next_init_index()
        if self.jobs is not None and self._job < 0 and self._last_obs is not None:
            return self._idle_observation()
        state_index = max(self._init_index, 0) % len(self.init_states)
        if self.perturbation == VARIED:  # this episode's own scene
            self._load(self.suite, self.task_index, state_index)
        self.dm_task.init_state = self.init_states[state_index]
        time_step = self.dm_env.reset()
        if self.expert is not None:
            self.expert.reset(
                expert_episode_seed(self.suite, self.task_index, state_index, self.expert_seed)
            )
        if self.action_noise:
            seed = expert_episode_seed(self.suite, self.task_index, state_index, self.expert_seed)
            self._noise_rng = np.random.default_rng([seed, 0xDA27])
        self._episode += 1
        self._elapsed = 0
        self._every_frame = self.render_every is None or (
            self.jobs is not None and self._job >= 0 and self.jobs.every_frame(self._job)
        )
        self._frames.clear()
        out = self._observe(time_step)
        out.update(self.full_done_spec.zero())
        if self.jobs is not None:
            self._last_obs = out
        return out

    def _idle_observation(self, done: bool = False) -> TensorDictBase:
        """The last observation, marked job -1 (an idle worker: the queue is empty)."""
        out = self._last_obs.clone()
        out["episode", "job"] = torch.tensor([-1], device=out.device)
        out["success"] = torch.zeros_like(out["success"])
        flags = torch.tensor([[False], [done], [done]], device=out.device)
        out.update({"terminated": flags[0], "truncated": flags[1], "done": flags[2]})
        if done:
            out["reward"] = torch.zeros(1, device=out.device)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.jobs is not None and self._job < 0 and self._last_obs is not None:
            return self._idle_observation(done=True)
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        if self.action_noise:  # DART: execute a perturbed action
            noise = self._noise_rng.normal(0.0, self.action_noise, size=action.shape)
            action = np.clip(action + noise, -1.0, 1.0)
        time_step = self.dm_env.step(action)
        self._elapsed += 1
        success = bool(time_step.observation["success"][0])
        truncated = self._elapsed >= self.max_steps and not success
        out = self._observe(time_step)
        flags = torch.tensor([[success], [truncated], [success or truncated]])  # one tensor
        out.update(
            {
                "reward": flags[0].float(),
                "terminated": flags[0],
                "truncated": flags[1],
                "done": flags[2],
            }
        )
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def close(self, *, raise_if_closed: bool = True):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(raise_if_closed=raise_if_closed)


_SCALAR = torch.Size([])
_CPU = torch.device("cpu")


def make_env(suite: str, task: int, **kwargs) -> TabletopEnv:
    """A TorchRL env for ``suite``/``task``; see :class:`TabletopEnv` for the options."""
    return TabletopEnv(suite, task, **kwargs)
