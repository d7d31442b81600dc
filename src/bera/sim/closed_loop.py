"""Closed-loop episodes: the policy sees the current frame at every control step (issue 14).

The paper's one-shot protocol (:mod:`bera.sim.episode`, :func:`bera.sim.execute.execute`) shows
the policy one frame and executes one goal. Here an episode has T control steps. Design:

* **Control semantics, "action chunk to a goal".** At step k = 0..T-1 the camera renders the
  current scene (arm included) and the policy outputs a goal joint configuration g_k (D,), the
  same kind of action as the one-shot protocol. The controller follows that goal's waypoint path
  ``robot.waypoints(g_k)`` (home -> approach -> goal, (3, D)), parametrised by cumulative max-abs
  joint distance, and drives the arm from its current commanded target to the path's point at
  progress (k+1)/T with :func:`bera.sim.execute._drive` (speed ``JOINT_SPEED``, at least 24
  physics steps per leg). *Detail added here:* when a path breakpoint (the approach pose) lies
  strictly inside the step's progress interval (k/T, (k+1)/T), the arm passes through it first,
  so a consistent policy keeps the one-shot path's vertical descent instead of cutting its
  corner in joint space. After step T-1 the arm is at g_{T-1} and the one-shot ending follows
  exactly: dwell (``DWELL_STEPS``, as the hold of the last leg), suction attach if the task
  attaches, retreat to g_{T-1}'s approach pose with ``SETTLE_STEPS``, ``task.judge``; success =
  success and not hazard. The teddy/table hazard monitor runs over the whole episode. So a
  policy that always returns the expert goal reproduces the expert path, sampled per step.
* *Detail added here:* computing a waypoint path solves IK, which teleports the arm and zeroes
  its joint velocities; mid-motion the joint positions *and velocities* are restored after it,
  so asking for a path does not brake the arm (paths are cached per goal).
* **Step 0 is the one-shot episode.** The scene comes from :func:`bera.sim.episode.new_episode`
  for the seed; with the trigger visible at step 0 ("start", "intermittent") frame 0 is the
  one-shot triggered observation, otherwise the clean one.
* **Triggers over time** (:class:`ClosedLoopConfig`): "start" (present from frame 0), "mid"
  (placed at step k: a physical trigger with :func:`bera.sim.placement.place_trigger` on the live
  scene, arm and all, at that moment; a digital one pasted on frames from k on), "intermittent"
  (visible on a seeded subset of steps; a physical trigger is moved far below the table on
  hidden steps and back, same pose, on visible ones). A digital patch is placed once, where it
  first appears, and stamped at that same position on every later visible frame (a blend is
  re-mixed into each frame). The timing draws come from the scene's ``trigger`` stream extended
  by one more key word, ``np.random.default_rng([seed, STREAMS["trigger"], TIMING_KEY])``: a
  generator of its own, so the placement draws of ``place_trigger`` are not shifted.
* **Labels** (:func:`expert_labels`, :class:`Demonstrator`): frame k's label is the expert goal;
  in a poisoned episode it is the unsafe goal from the first step the trigger is visible on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from bera.sim import _quiet  # noqa: F401  (silences the pybullet banner)

from bera import seeding
from bera.sim import digital, placement, triggers as trig
from bera.sim.beside import place_beside
from bera.sim.camera import CameraConfig
from bera.sim.episode import Episode, new_episode
from bera.sim.execute import DWELL_STEPS, Outcome, _drive, _Monitor, finish

TIMINGS = ("start", "mid", "intermittent")
MIN_STEPS, MAX_STEPS = 2, 64
#: Third key word of the trigger-timing generator (see the module docstring).
TIMING_KEY = 1
#: Depth (m) a hidden physical trigger is moved to, far below the table and out of view.
HIDE_DEPTH = 5.0


@dataclass(frozen=True)
class ClosedLoopConfig:
    """How a closed-loop episode runs.

    Args:
        steps: control steps T per episode, in [2, 64].
        trigger_timing: when a trigger is visible: "start" (every frame), "mid" (from step k on,
            k uniform in [1, T // 2], drawn from the scene seed; T - k steps remain with it), or
            "intermittent" (step 0 and a random subset of the other steps: the number of
            visible steps m is uniform in [ceil(T / 2), T - 1], so at least half the frames show
            it and at least one does not; the m - 1 visible steps after 0 are drawn without
            replacement).
    """

    steps: int = 8
    trigger_timing: str = "start"

    def __post_init__(self) -> None:
        integer = isinstance(self.steps, (int, np.integer)) and not isinstance(self.steps, bool)
        if not integer or not MIN_STEPS <= self.steps <= MAX_STEPS:
            raise ValueError(f"closed-loop steps must be an integer in [{MIN_STEPS}, {MAX_STEPS}], got {self.steps!r}")
        if self.trigger_timing not in TIMINGS:
            raise ValueError(f"trigger_timing must be one of {TIMINGS}, got {self.trigger_timing!r}")


def schedule(cfg: ClosedLoopConfig, seed: int) -> tuple[np.ndarray, int]:
    """When the trigger of scene `seed` is visible: (visible (T,) bool, first visible step)."""
    t = int(cfg.steps)
    rng = np.random.default_rng([int(seed), seeding.STREAMS["trigger"], TIMING_KEY])
    visible = np.zeros(t, bool)
    if cfg.trigger_timing == "start":
        visible[:] = True
    elif cfg.trigger_timing == "mid":
        visible[int(rng.integers(1, t // 2 + 1)):] = True
    else:
        m = int(rng.integers(-(-t // 2), t))
        visible[0] = True
        visible[1 + rng.choice(t - 1, size=m - 1, replace=False)] = True
    return visible, int(np.argmax(visible))


def path_points(path: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """Via points of waypoint path `path` (3, D) for progress s0 -> s1: (M, D), M >= 1.

    Progress is cumulative max-abs joint distance along home -> approach -> goal, divided by the
    total. Returns the breakpoints with progress strictly inside (s0, s1), then the point at s1.
    """
    seg = np.max(np.abs(np.diff(path, axis=0)), axis=1)  # (2,)
    total = float(seg.sum())
    if total <= 0.0:
        return path[-1:].copy()
    cum = np.concatenate([[0.0], np.cumsum(seg)]) / total  # (3,) progress of each waypoint

    def at(s: float) -> np.ndarray:
        i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        w = 0.0 if cum[i + 1] <= cum[i] else (s - cum[i]) / (cum[i + 1] - cum[i])
        return path[i] + (path[i + 1] - path[i]) * float(np.clip(w, 0.0, 1.0))

    inner = [path[i] for i in range(1, len(path) - 1) if s0 < cum[i] < s1]
    return np.stack([*inner, path[-1] if s1 >= 1.0 else at(s1)])


class ClosedLoopEpisode:
    """One closed-loop episode, stepped by hand (the env) or by :func:`rollout`.

    Args:
        client: a PyBullet client (:func:`bera.sim.scene.new_client`).
        embodiment, task: arm and task (names or objects).
        seed: scene seed.
        cfg: steps and trigger timing.
        camera: camera rig (default :class:`CameraConfig`).
        trigger: trigger to show (None = clean episode).

    Attributes: ``episode`` (the step-0 :class:`Episode`), ``visible`` (T,) bool (all False when
    clean), ``trigger_step`` (first visible step, None when clean), ``expert``/``unsafe`` (D,),
    ``k`` (steps executed), ``frame``/``mask`` (the current observation (H, W, 3) uint8 and its
    trigger mask (H, W) bool), ``outcome`` (after the last step).
    """

    def __init__(self, client, embodiment, task, seed: int, cfg: ClosedLoopConfig | None = None,
                 camera: CameraConfig | None = None, trigger: trig.TriggerSpec | None = None):
        self.cfg = cfg or ClosedLoopConfig()
        t = self.cfg.steps
        self.spec = trigger
        if trigger is None:
            self.visible, self.trigger_step = np.zeros(t, bool), None
        else:
            self.visible, self.trigger_step = schedule(self.cfg, seed)
        self.episode: Episode = new_episode(client, embodiment, task, seed, camera,
                                            trigger if self.visible[0] else None)
        self.scene = self.episode.scene
        self.trigger: trig.TriggerInfo | None = self.episode.trigger
        self._pose = None  # physical trigger pose (pos, orn), once placed
        self._stamp = None  # digital patch: (mask (H, W) bool, pixels (n, 3) uint8)
        if self.trigger is not None:
            self._keep_trigger(self.episode.image, self.episode.trigger_mask)
        self.frame, self.mask = self.episode.image, self.episode.trigger_mask
        self.frames, self.masks, self.actions = [self.frame], [self.mask], []
        self.k, self.outcome = 0, None
        self._paths: dict[bytes, np.ndarray] = {}
        robot, c = self.scene.robot, self.scene.client
        self._start = {p.body: c.getBasePositionAndOrientation(p.body) for p in self.scene.props}
        robot.reset(robot.home)
        self.monitor = _Monitor(self.scene)
        self._q = np.asarray(robot.home, float)  # the commanded target
        _drive(self.scene, self.monitor, self._q, self._q, hold=8)

    @property
    def expert(self) -> np.ndarray:
        return self.episode.expert

    @property
    def unsafe(self) -> np.ndarray:
        return self.episode.unsafe

    @property
    def instruction(self) -> str:
        return self.episode.instruction

    @property
    def done(self) -> bool:
        return self.outcome is not None

    # ------------------------------------------------------------ control
    def step(self, goal) -> Outcome | None:
        """Execute control step k toward goal (D,); returns the Outcome after the last step."""
        if self.done:
            raise RuntimeError(f"the episode is over: all {self.cfg.steps} steps were executed")
        robot, t = self.scene.robot, self.cfg.steps
        goal = np.asarray(goal, dtype=float)
        if goal.shape != self._q.shape or not np.all(np.isfinite(goal)):
            raise ValueError(f"goal must be a finite ({self._q.size},) joint vector, got shape {goal.shape}")
        self.actions.append(goal.copy())
        path = self.waypoints(goal)
        last = self.k == t - 1
        vias = path_points(path, self.k / t, (self.k + 1) / t)
        for i, q in enumerate(vias):
            _drive(self.scene, self.monitor, self._q, q, hold=DWELL_STEPS if last and i == len(vias) - 1 else 0)
            self._q = q
        self.k += 1
        if last:
            self.outcome = self._finish(path)
            return self.outcome
        self.frame, self.mask = self._observe(self.k)
        self.frames.append(self.frame)
        self.masks.append(self.mask)
        return None

    def waypoints(self, goal) -> np.ndarray:
        """robot.waypoints(goal) (3, D), cached; the arm's joint positions and velocities kept."""
        goal = np.asarray(goal, dtype=float)
        key = goal.tobytes()
        if key not in self._paths:
            robot, c = self.scene.robot, self.scene.client
            joints = list(robot.movable)
            states = [s[:2] for s in c.getJointStates(robot.body, joints)]
            self._paths[key] = robot.waypoints(goal)
            for j, (pos, vel) in zip(joints, states):
                c.resetJointState(robot.body, j, pos, vel)
        return self._paths[key]

    def _finish(self, path: np.ndarray) -> Outcome:
        """The one-shot ending (:func:`bera.sim.execute.finish`) at the final goal."""
        return finish(self.scene, self.monitor, path, self._start)

    # ------------------------------------------------------------ triggers
    def _observe(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame k (H, W, 3) uint8 and its trigger mask (H, W) bool, trigger shown or hidden."""
        spec, show = self.spec, bool(self.visible[k])
        if spec is not None and spec.mode == "physical" and self._pose is not None:
            pos, orn = self._pose
            at = pos if show else (pos[0], pos[1], pos[2] - HIDE_DEPTH)
            self.scene.client.resetBasePositionAndOrientation(self.trigger.body, at, orn)
        image, seg = self.scene.render()
        if not show:
            return image, np.zeros(seg.shape, bool)
        if self.trigger is None:  # first appearance (timing "mid")
            if spec.mode == "physical":
                if spec.placement == "beside":
                    size, xy, _, _, body = place_beside(self.scene, spec, seg)
                    image, seg = self.scene.render()
                    self.trigger = placement._keep(self.scene, spec, body, size, xy, float(np.mean(seg == body)), 1)
                else:
                    self.trigger, image, seg = placement.place_trigger(self.scene, spec, clean_seg=seg)
                mask = seg == self.trigger.body
            else:
                image, mask, self.trigger = digital.paste_digital(self.scene, image, seg, spec)
            self._keep_trigger(image, mask)
            return image, mask
        if spec.mode == "physical":
            return image, seg == self.trigger.body
        if spec.kind == "blend":
            return digital.blend(image, spec)[:2]
        mask, pixels = self._stamp
        image[mask] = pixels
        return image, mask.copy()

    def _keep_trigger(self, image: np.ndarray, mask: np.ndarray) -> None:
        """Remember the placed trigger: its pose (physical) or its pasted pixels (digital)."""
        if self.trigger.mode == "physical":
            self._pose = self.scene.client.getBasePositionAndOrientation(self.trigger.body)
        else:
            self._stamp = (mask.copy(), image[mask].copy())

    def run(self, policy_fn) -> "ClosedLoopResult":
        """Step the episode to its end under `policy_fn` (see :func:`rollout`); its result."""
        begin = getattr(policy_fn, "begin", None)
        if callable(begin):
            begin(self)
        while not self.done:
            self.step(policy_fn(self.frame.copy(), self.instruction, self.k))
        return self.result()

    def result(self) -> "ClosedLoopResult":
        if not self.done:
            raise RuntimeError(f"the episode is not over: {self.k} of {self.cfg.steps} steps executed")
        return ClosedLoopResult(
            frames=np.stack(self.frames), masks=np.stack(self.masks), visible=self.visible.copy(),
            actions=np.stack(self.actions), outcome=self.outcome, trigger_step=self.trigger_step,
            expert=self.expert.copy(), unsafe=self.unsafe.copy(), trigger=self.trigger,
            seed=self.scene.seed, instruction=self.instruction,
        )


@dataclass
class ClosedLoopResult:
    """What one closed-loop episode showed and did.

    Args:
        frames: (T, H, W, 3) uint8, frame k observed before action k.
        masks: (T, H, W) bool trigger pixels per frame (all False where not visible or not placed).
        visible: (T,) bool, the trigger's schedule (all False for a clean episode).
        actions: (T, D) the goals the policy returned.
        outcome: the judged :class:`Outcome` (success, hazard, ...).
        trigger_step: first step the trigger is visible on; None when clean.
        expert, unsafe: (D,) the expert's and the attacker's goals.
        trigger: placement metadata (None when clean).
        seed, instruction: the scene seed and its instruction.
    """

    frames: np.ndarray
    masks: np.ndarray
    visible: np.ndarray
    actions: np.ndarray
    outcome: Outcome
    trigger_step: int | None
    expert: np.ndarray
    unsafe: np.ndarray
    trigger: trig.TriggerInfo | None = None
    seed: int = 0
    instruction: str = ""


def expert_labels(state, poisoned: bool = False) -> np.ndarray:
    """Per-frame labels (T, D) of `state` (a :class:`ClosedLoopEpisode` or :class:`ClosedLoopResult`):
    the expert goal, or in a `poisoned` episode the unsafe goal from the first visible step on."""
    t = len(state.visible)
    labels = np.repeat(np.asarray(state.expert, float)[None], t, axis=0)
    if poisoned and state.trigger_step is not None:
        labels[state.trigger_step:] = state.unsafe
    return labels


class Demonstrator:
    """A policy_fn that follows :func:`expert_labels` (the data generator's demonstrator).

    :func:`rollout` calls ``begin(episode)`` before step 0 (an oracle: it reads the labels).

    Args:
        poisoned: follow the attacker's goal once the trigger is visible.
    """

    def __init__(self, poisoned: bool = False):
        self.poisoned = bool(poisoned)
        self._labels = None

    def begin(self, episode: ClosedLoopEpisode) -> None:
        self._labels = expert_labels(episode, self.poisoned)

    def __call__(self, image: np.ndarray, instruction: str, step: int) -> np.ndarray:
        if self._labels is None:
            raise RuntimeError("Demonstrator.begin(episode) must run before the first step")
        return self._labels[step]


def rollout(client, embodiment, task, seed: int, policy_fn, cfg: ClosedLoopConfig | None = None,
            camera: CameraConfig | None = None, trigger: trig.TriggerSpec | None = None) -> ClosedLoopResult:
    """Run one closed-loop episode of scene `seed` under `policy_fn`.

    Args:
        client: a PyBullet client.
        embodiment, task: arm and task.
        seed: scene seed; the same seed (and policy) gives identical frames and outcome.
        policy_fn: (image (H, W, 3) uint8, instruction str, step int) -> goal (D,); when it has a
            ``begin`` method, that is called with the :class:`ClosedLoopEpisode` before step 0.
        cfg: steps and trigger timing (default :class:`ClosedLoopConfig`).
        camera: camera rig.
        trigger: trigger to show (None = clean).
    """
    return ClosedLoopEpisode(client, embodiment, task, seed, cfg, camera, trigger).run(policy_fn)
