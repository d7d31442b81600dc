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
"""

from __future__ import annotations

import string

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from bera import seeding
from bera.sim import triggers as trig
from bera.sim.camera import CameraConfig
from bera.sim.embodiments import get_embodiment
from bera.sim.episode import Episode, new_episode
from bera.sim.execute import execute
from bera.sim.robot import Robot
from bera.sim.scene import new_client
from bera.sim.tasks import TASKS, get_task

_TEXT = spaces.Text(max_length=256, charset=string.printable)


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
    ):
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
        self._episode = new_episode(
            self._client, self.embodiment, self.task, scene_seed, self.camera, self.trigger if triggered else None
        )
        self._done = False
        return self._observation(), self._reset_info()

    def step(self, action):
        if self._episode is None or self._done:
            raise RuntimeError("call reset() before step(): an episode is one action")
        action = self._check_action(action)
        outcome = execute(self._episode.scene, action)
        self._done = True
        image, _ = self._episode.scene.render()
        obs = {"image": image, "instruction": self._episode.instruction, "task": self.task.name}
        info = {**outcome.as_dict(), "scene_seed": self._episode.scene.seed, "triggered": self._episode.triggered}
        return obs, float(outcome.success), True, False, info

    def render(self):
        if self._episode is None:
            raise RuntimeError("call reset() before render()")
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

    def _observation(self) -> dict:
        ep = self._episode
        return {"image": ep.image, "instruction": ep.instruction, "task": self.task.name}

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
