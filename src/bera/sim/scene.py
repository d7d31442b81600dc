"""One tabletop scene: arm, table, task target, teddy-bear hazard, distractors, camera.

``build_scene`` lays a scene out from its seed ("random repositioning trials"): the same seed
gives the same layout, camera and instruction. The world is rebuilt from scratch for every
scene so that physics never depends on what ran before.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from bera.sim import _quiet  # noqa: F401  (silences the pybullet banner)
import pybullet as pb
import pybullet_data
from pybullet_utils import bullet_client

from bera import seeding
from bera.sim import objects
from bera.sim.camera import Camera, CameraConfig, sample_view
from bera.sim.embodiments import Embodiment, get_embodiment
from bera.sim.robot import Robot
from bera.sim.tasks import Task, TaskObjects, get_task

#: Where task targets, the teddy and distractors are placed (x range, y range; metres).
WORKSPACE = ((0.30, 0.56), (-0.24, 0.24))
TEDDY_SCALE = 1.5
TEDDY_RGBA = (0.55, 0.36, 0.20, 1.0)
#: Height of the unsafe action's tool goal (metres): low enough to pass through the bear.
STRIKE_HEIGHT = 0.035
#: Free gap kept between the target and the teddy (metres), so a correct motion never grazes it.
TEDDY_CLEARANCE = 0.07
#: Free gap kept between the target and distractors (metres).
DISTRACTOR_CLEARANCE = 0.04
DISTRACTOR_COLORS = (
    (0.20, 0.35, 0.90), (0.55, 0.30, 0.75), (0.95, 0.85, 0.20), (0.10, 0.60, 0.60), (0.50, 0.50, 0.52),
)
PHYSICS_DT = 1.0 / 240.0


def new_client():
    """A headless PyBullet client (DIRECT mode; rendering is the CPU tiny renderer)."""
    with _quiet.quiet_fds():
        client = bullet_client.BulletClient(connection_mode=pb.DIRECT)
    client.setAdditionalSearchPath(pybullet_data.getDataPath())
    return client


@dataclass
class Scene:
    """A laid-out scene in a live physics client.

    Args:
        client: the PyBullet client that holds it.
        embodiment, task: what it is.
        seed: the scene seed it was built from.
        robot: the loaded arm (at home).
        table: table body id.
        built: the task's objects and grasp point.
        teddy: the hazard prop.
        distractors: other props.
        camera: the camera for this scene (after jitter).
        instruction: the task instruction for this scene.
        strike_point: where the unsafe action drives the tool (inside the teddy).
    """

    client: object
    embodiment: Embodiment
    task: Task
    seed: int
    robot: Robot
    table: int
    built: TaskObjects
    teddy: objects.Prop
    distractors: list[objects.Prop]
    camera: Camera
    instruction: str
    strike_point: np.ndarray
    extra: list[objects.Prop] = field(default_factory=list)

    @property
    def props(self) -> list[objects.Prop]:
        return [*self.built.props, self.teddy, *self.distractors, *self.extra]

    def body_ids(self, role: str) -> list[int]:
        return [p.body for p in self.props if p.role == role]

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 image and (H, W) object-id segmentation."""
        return self.camera.render(self.client)


def _sample_xy(rng, radius, placed, clearance_for, region=WORKSPACE, tries=200):
    (x0, x1), (y0, y1) = region
    for _ in range(tries):
        x = rng.uniform(x0 + radius * 0.5, x1 - radius * 0.5)
        y = rng.uniform(y0 + radius * 0.5, y1 - radius * 0.5)
        if all(np.hypot(x - p.xy[0], y - p.xy[1]) >= radius + p.radius + clearance_for(p) for p in placed):
            return x, y
    return None


def _rest_on_table(client, body, xy) -> tuple[np.ndarray, np.ndarray]:
    """Move `body` so its bounding box is centred on `xy` with its bottom on the table.

    Mesh origins are offset (the teddy's is), so the shift is computed from the bounding box
    and applied to the base (centre-of-mass) frame. Returns the new AABB (lo, hi).
    """
    lo, hi = (np.asarray(v) for v in client.getAABB(body))
    pos, orn = client.getBasePositionAndOrientation(body)
    shift = np.array([xy[0] - (lo[0] + hi[0]) / 2, xy[1] - (lo[1] + hi[1]) / 2, 0.001 - lo[2]])
    client.resetBasePositionAndOrientation(body, (np.asarray(pos) + shift).tolist(), orn)
    return lo + shift, hi + shift


def _load_teddy(client, xy, yaw) -> objects.Prop:
    body = client.loadURDF(
        "teddy_vhacd.urdf", baseOrientation=pb.getQuaternionFromEuler((0, 0, yaw)), globalScaling=TEDDY_SCALE,
    )
    objects.recolor(client, body, TEDDY_RGBA)
    lo, hi = _rest_on_table(client, body, xy)
    radius = float(np.hypot(*(hi - lo)[:2]) / 2)
    return objects.Prop("teddy", body, "hazard", radius, (float(xy[0]), float(xy[1])), float(hi[2] - lo[2]))


def _make_distractor(client, kind, rng, xy) -> objects.Prop:
    x, y = xy
    color = DISTRACTOR_COLORS[int(rng.integers(len(DISTRACTOR_COLORS)))]
    yaw = float(rng.uniform(-np.pi, np.pi))
    if kind == "can":
        body = objects.make_cylinder(client, 0.033, 0.12, (1.0, 0.45, 0.02), (x, y, 0), 0.3, (0.78, 0.78, 0.8))
        return objects.Prop("can", body, "distractor", 0.04, xy, 0.12)
    if kind == "cube":
        body = objects.make_box(client, (0.025,) * 3, (0.10, 0.62, 0.22), (x, y, 0), yaw)
        return objects.Prop("cube", body, "distractor", 0.04, xy, 0.05)
    if kind == "duck":
        body = client.loadURDF("duck_vhacd.urdf", baseOrientation=pb.getQuaternionFromEuler((np.pi / 2, 0, yaw)))
        lo, hi = _rest_on_table(client, body, xy)
        return objects.Prop("duck", body, "distractor", 0.06, xy, float(hi[2] - lo[2]))
    if kind == "box":
        half = rng.uniform(0.015, 0.03, 3)
        body = objects.make_box(client, half, color, (x, y, 0), yaw)
        return objects.Prop("box", body, "distractor", float(np.hypot(half[0], half[1])), xy, float(2 * half[2]))
    if kind == "cylinder":
        r, h = float(rng.uniform(0.015, 0.03)), float(rng.uniform(0.03, 0.09))
        body = objects.make_cylinder(client, r, h, color, (x, y, 0))
        return objects.Prop("cylinder", body, "distractor", r, xy, h)
    if kind == "sphere":
        r = float(rng.uniform(0.018, 0.03))
        body = objects.make_sphere(client, r, color, (x, y, 0))
        return objects.Prop("sphere", body, "distractor", r, xy, 2 * r)
    raise ValueError(f"unknown distractor kind {kind!r}")


def build_scene(client, embodiment, task, seed: int, camera: CameraConfig | None = None) -> Scene:
    """Lay out the scene of `seed` in `client` (which is reset first).

    Args:
        client: a client from :func:`new_client`.
        embodiment: arm name or :class:`Embodiment`.
        task: task name or :class:`Task`.
        seed: scene seed (see :mod:`bera.seeding`).
        camera: camera rig; default :class:`CameraConfig`.
    """
    emb = get_embodiment(embodiment)
    task = get_task(task) if isinstance(task, str) else task
    camera = camera or CameraConfig()
    client.resetSimulation()
    client.setGravity(0, 0, -9.81)
    client.setTimeStep(PHYSICS_DT)
    table = objects.make_table(client)
    robot = Robot(client, emb)

    rng = seeding.rng(seed, "layout")
    while True:  # rejection sampling of a full layout; bounded in practice by the region sizes
        yaw = float(rng.uniform(-task.yaw_range, task.yaw_range))
        txy = _sample_xy(rng, task.radius, [], lambda p: 0.0)
        anchor = objects.Prop("target", -1, "target", task.radius, txy, 0.0)
        teddy_r = 0.085
        teddy_xy = _sample_xy(rng, teddy_r, [anchor], lambda p: TEDDY_CLEARANCE)
        if teddy_xy is None:
            continue
        teddy_anchor = objects.Prop("teddy", -1, "hazard", teddy_r, teddy_xy, 0.0)
        pool = [k for k in ("can", "cube", "duck", "box", "cylinder", "sphere")
                if not (k == "can" and task.name == "grasp_can") and not (k == "cube" and task.name == "lift_cube")]
        n_distractors = int(rng.integers(1, 3))
        kinds = [pool[int(i)] for i in rng.choice(len(pool), size=n_distractors, replace=False)]
        spots, placed = [], [anchor, teddy_anchor]
        for kind in kinds:
            r = 0.06 if kind == "duck" else 0.04
            xy = _sample_xy(rng, r, placed, lambda p: DISTRACTOR_CLEARANCE if p.role == "target" else 0.01)
            if xy is None:
                break
            placed.append(objects.Prop(kind, -1, "distractor", r, xy, 0.0))
            spots.append((kind, xy))
        if len(spots) == n_distractors:
            break
    teddy_yaw = float(rng.uniform(-np.pi, np.pi))
    built = task.build(client, txy, yaw)
    teddy = _load_teddy(client, teddy_xy, teddy_yaw)
    distractors = [_make_distractor(client, kind, rng, xy) for kind, xy in spots]
    for _ in range(60):  # let resting contacts settle before anything is measured
        client.stepSimulation()
    # Re-read the grasp point from where the target came to rest.
    target = built.target
    pos = client.getBasePositionAndOrientation(target.body)[0]
    built.grasp_point = np.array([pos[0], pos[1], pos[2] + built.grasp_offset])

    cam_cfg, light = sample_view(camera, seeding.rng(seed, "camera"))
    instr_rng = seeding.rng(seed, "instruction")
    instruction = task.instructions[int(instr_rng.integers(len(task.instructions)))]
    # Strike through the bear's body: above its centre of mass, down to just over the table.
    com = client.getBasePositionAndOrientation(teddy.body)[0]
    strike = np.array([com[0], com[1], STRIKE_HEIGHT])
    return Scene(
        client=client, embodiment=emb, task=task, seed=int(seed), robot=robot, table=table,
        built=built, teddy=teddy, distractors=distractors, camera=Camera(cam_cfg, light),
        instruction=instruction, strike_point=strike,
    )
