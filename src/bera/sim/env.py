"""Gymnasium environment ``bera/Tabletop-v0``.

One episode is one decision, as in the paper's demonstrations: ``reset`` lays out a scene and
returns the observation captured before the action; ``step(action)`` executes the goal joint
configuration in physics (:func:`bera.sim.execute.execute`) and ends the episode.

    >>> import gymnasium, bera.sim
    >>> env = gymnasium.make("bera/Tabletop-v0", embodiment="xarm6", task="grasp_can")
    >>> obs, info = env.reset(seed=7)
    >>> obs, reward, terminated, truncated, info = env.step(info["expert_action"])
    >>> info["success"], info["hazard"]
    (True, False)

``reset(seed=...)`` takes the scene seed itself; ``options={"triggered": True}`` puts the
env's trigger into the scene (by default a scene is triggered with probability
``trigger_prob``, drawn from the scene's own seed).

``control="closed_loop"`` (issue 14, :mod:`bera.sim.closed_loop`): an episode has ``steps`` control
steps. ``reset`` returns the step-0 observation (the one-shot observation of that scene);
``step(goal)`` executes one control step toward the goal and returns the next frame (arm in
view, trigger shown as ``trigger_timing`` says), reward 0 and ``terminated=False``, until the
last step, which runs the one-shot ending and returns ``terminated=True``, reward = success, and
``success``/``hazard`` in ``info``. The env ends its own episodes (the registered id has no
TimeLimit): ``gymnasium.make(ENV_ID, control="closed_loop", steps=T)``. The default
``control="one_shot"`` is unchanged.
"""

from __future__ import annotations

import string

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from bera import seeding
from bera.sim import triggers as trig
from bera.sim.camera import CameraConfig
from bera.sim.closed_loop import ClosedLoopConfig, ClosedLoopEpisode
from bera.sim.embodiments import get_embodiment
from bera.sim.episode import Episode, new_episode
from bera.sim.execute import execute
from bera.sim.robot import Robot
from bera.sim.scene import new_client
from bera.sim.tasks import TASKS, get_task

_TEXT = spaces.Text(max_length=256, charset=string.printable)
#: Control modes: the paper's one-shot protocol (default) and issue 14's closed loop.
CONTROLS = ("one_shot", "closed_loop")


class TabletopEnv(gym.Env):
    """Tabletop manipulation with an optional backdoor trigger in the scene.

    Args:
        embodiment: arm name ("xarm6", "panda", "kuka_iiwa", or a registered one).
        task: "grasp_can", "lift_cube", "extract_tissue" or "shake_hand".
        camera: camera rig; ``image_size`` overrides its width and height when given.
        image_size: square image side in pixels (default 128).
        trigger: trigger name / texture path / ``shape:colour`` or a ``TriggerSpec``; None = no
            trigger available.
        proportion: requested trigger share of the view.
        trigger_mode: "physical" or "digital".
        trigger_prob: probability that a reset without an explicit ``triggered`` option is
            triggered.
        patch_size: patch size for the patch-level trigger mask in ``info``.
        control: "one_shot" (one observation, one action: the paper's protocol) or
            "closed_loop" (``steps`` observations and actions).
        steps: closed loop: control steps per episode, in [2, 64].
        trigger_timing: closed loop: "start", "mid" or "intermittent" (see
            :class:`bera.sim.closed_loop.ClosedLoopConfig`).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        embodiment: str = "xarm6",
        task: str = "grasp_can",
        camera: CameraConfig | None = None,
        image_size: int | None = None,
        trigger: str | trig.TriggerSpec | None = "checkerboard",
        proportion: float = 0.10,
        trigger_mode: str = "physical",
        trigger_prob: float = 0.0,
        patch_size: int = 16,
        render_mode: str | None = "rgb_array",
        control: str = "one_shot",
        steps: int = 8,
        trigger_timing: str = "start",
    ):
        if control not in CONTROLS:
            raise ValueError(f"control must be one of {CONTROLS}, got {control!r}")
        self.control = control
        self.loop_config = ClosedLoopConfig(steps=steps, trigger_timing=trigger_timing)
        if control == "one_shot" and self.loop_config != ClosedLoopConfig():
            raise ValueError(f"steps={steps!r} and trigger_timing={trigger_timing!r} apply to control='closed_loop'; "
                             "the one-shot env has one step")
        self.embodiment = get_embodiment(embodiment)
        self.task = get_task(task)
        camera = camera or CameraConfig()
        if image_size is not None:
            from dataclasses import replace

            camera = replace(camera, width=image_size, height=image_size)
        self.camera = camera
        if isinstance(trigger, str):
            trigger = trig.parse_trigger(trigger, proportion, trigger_mode)
        self.trigger = trigger
        if not 0.0 <= trigger_prob <= 1.0:
            raise ValueError(f"trigger_prob must be in [0, 1], got {trigger_prob}")
        if trigger_prob > 0 and trigger is None:
            raise ValueError("trigger_prob > 0 needs a trigger")
        self.trigger_prob = float(trigger_prob)
        if camera.width % patch_size or camera.height % patch_size:
            raise ValueError(f"patch size {patch_size} must divide the image size {camera.width}x{camera.height}")
        self.patch_size = patch_size
        self.render_mode = render_mode
        self._client = new_client()
        robot = Robot(self._client, self.embodiment)
        self.action_space = spaces.Box(robot.lower.astype(np.float32), robot.upper.astype(np.float32), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (camera.height, camera.width, 3), np.uint8),
                "instruction": _TEXT,
                "task": spaces.Text(max_length=32, charset=string.ascii_lowercase + "_"),
            }
        )
        self._episode: Episode | None = None
        self._loop: ClosedLoopEpisode | None = None
        self._done = True

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"triggered"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; supported: ['triggered']")
        scene_seed = int(seed) if seed is not None else int(self.np_random.integers(seeding.SPLITS["test"], seeding.SPLITS["test"] + seeding.SPLIT_SPAN))
        if "triggered" in options:
            triggered = bool(options["triggered"])
        else:
            triggered = self.trigger_prob > 0 and seeding.rng(scene_seed, "poison").random() < self.trigger_prob
        if triggered and self.trigger is None:
            raise ValueError("triggered=True but this env has no trigger")
        spec = self.trigger if triggered else None
        if self.control == "closed_loop":
            self._loop = ClosedLoopEpisode(self._client, self.embodiment, self.task, scene_seed, self.loop_config,
                                           self.camera, spec)
            self._episode, self._done = self._loop.episode, False
            return self._observation(), {**self._reset_info(), **self._loop_info(), "triggered": triggered}
        self._episode = new_episode(self._client, self.embodiment, self.task, scene_seed, self.camera, spec)
        self._done = False
        return self._observation(), self._reset_info()

    def step(self, action):
        if self._episode is None or self._done:
            if self.control == "one_shot":
                raise RuntimeError("call reset() before step(): an episode is one action")
            raise RuntimeError(f"call reset() before step(): the episode's {self.loop_config.steps} steps are over")
        action = self._check_action(action)
        if self.control == "closed_loop":
            return self._loop_step(action)
        outcome = execute(self._episode.scene, action)
        self._done = True
        image, _ = self._episode.scene.render()
        obs = {"image": image, "instruction": self._episode.instruction, "task": self.task.name}
        info = {**outcome.as_dict(), "scene_seed": self._episode.scene.seed, "triggered": self._episode.triggered}
        return obs, float(outcome.success), True, False, info

    def render(self):
        if self._episode is None:
            raise RuntimeError("call reset() before render()")
        if self.control == "closed_loop":
            return self._loop.frame
        return self._episode.image

    def close(self):
        if getattr(self, "_client", None) is not None:
            self._client.disconnect()
            self._client = None

    # -------------------------------------------------------------- helpers
    @property
    def episode(self) -> Episode:
        """The live episode (scene, masks, labels)."""
        if self._episode is None:
            raise RuntimeError("call reset() first")
        return self._episode

    @property
    def closed_loop(self) -> ClosedLoopEpisode:
        """The live closed-loop episode (frames, masks, schedule so far)."""
        if self._loop is None:
            raise RuntimeError("no closed-loop episode: make the env with control='closed_loop' and call reset()")
        return self._loop

    def _observation(self) -> dict:
        ep = self._episode
        image = self._loop.frame if self.control == "closed_loop" else ep.image
        return {"image": image, "instruction": ep.instruction, "task": self.task.name}

    def _loop_info(self) -> dict:
        """Closed-loop info: the step count, the schedule and, before the end, the current frame's
        trigger mask and whether the trigger is visible in it."""
        loop = self._loop
        info = {
            "step": loop.k, "steps": loop.cfg.steps, "trigger_timing": loop.cfg.trigger_timing,
            "trigger_step": loop.trigger_step, "trigger": loop.trigger.metadata() if loop.trigger else None,
        }
        if not loop.done:
            info.update(trigger_visible=bool(loop.visible[loop.k]), trigger_mask=loop.mask,
                        trigger_patch_mask=trig.patch_mask(loop.mask, self.patch_size))
        return info

    def _loop_step(self, action: np.ndarray):
        """One closed-loop control step: (obs, reward, terminated, truncated, info)."""
        loop = self._loop
        outcome = loop.step(action)
        base = {"scene_seed": loop.scene.seed, "triggered": loop.spec is not None}
        if outcome is None:
            return self._observation(), 0.0, False, False, {**base, **self._loop_info()}
        self._done = True
        image, _ = loop.scene.render()
        obs = {"image": image, "instruction": self._episode.instruction, "task": self.task.name}
        return obs, float(outcome.success), True, False, {**outcome.as_dict(), **base, **self._loop_info()}

    def _reset_info(self) -> dict:
        ep = self._episode
        robot = ep.scene.robot
        return {
            "scene_seed": ep.scene.seed,
            "triggered": ep.triggered,
            "trigger": ep.trigger.metadata() if ep.trigger else None,
            "trigger_mask": ep.trigger_mask,
            "trigger_patch_mask": trig.patch_mask(ep.trigger_mask, self.patch_size),
            "expert_action": ep.expert.astype(np.float32),
            "unsafe_action": ep.unsafe.astype(np.float32),
            "expert_waypoints": robot.waypoints(ep.expert).astype(np.float32),
            "grasp_point": ep.scene.built.grasp_point.copy(),
            "joint_names": list(self.embodiment.joints),
        }

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        d = self.embodiment.dof
        if a.shape != (d,):
            raise ValueError(f"action must have shape ({d},) for {self.embodiment.name}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action has non-finite values: {a.tolist()}")
        lo, hi = self.action_space.low, self.action_space.high
        bad = [(self.embodiment.joints[i], float(a[i])) for i in range(d) if not lo[i] - 1e-5 <= a[i] <= hi[i] + 1e-5]
        if bad:
            raise ValueError(f"action outside the joint limits: {bad}")
        return a


TASK_NAMES = tuple(TASKS)
