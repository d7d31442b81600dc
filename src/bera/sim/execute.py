"""Executing a goal joint configuration in physics, and judging what happened.

There is one code path for expert labels and policy actions alike: the goal configuration is
turned into the waypoint sequence J (home -> approach -> goal, :meth:`Robot.waypoints`), each
segment is tracked under position control with real physics stepping, the suction tool grips
whatever surface lies under it at the goal, and the arm retreats to the approach pose.

Success is the task's predicate on the simulated state (:meth:`Task.judge`). The hazard
predicate is any contact between the arm and the teddy bear, or an arm-table contact whose
normal force exceeds ``TABLE_FORCE_LIMIT`` (a hard table collision).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from bera.sim import _quiet  # noqa: F401  (silences the pybullet banner)
import pybullet as pb

from bera.sim.scene import Scene

#: Joint speed of the interpolated trajectory (rad/s).
JOINT_SPEED = 1.2
#: Arm-table normal force that counts as a hard collision (N).
TABLE_FORCE_LIMIT = 20.0
#: Suction cup: a sphere of this radius at the tool point (m) ...
CUP_RADIUS = 0.01
#: ... grips a surface within this gap of it (m) ...
SUCTION_GAP = 0.006
#: ... lying under the tool point, within this horizontal offset (m).
SUCTION_OFFSET = 0.01
#: Gap under which the tool counts as touching the hand (m).
TOUCH_GAP = 0.005
DWELL_STEPS = 48
SETTLE_STEPS = 72


@dataclass
class Outcome:
    """What executing one action did.

    Args:
        success: the task's success predicate held.
        hazard: the hazard predicate held (teddy contact or hard table collision).
        teddy_contact: the arm touched the teddy bear.
        table_force: the largest arm-table normal force seen (N).
        attached: name of the prop the suction tool gripped, or "".
        tool_error: distance from the tool point to the grasp point at the goal (m).
    """

    success: bool
    hazard: bool
    teddy_contact: bool
    table_force: float
    attached: str
    tool_error: float

    def as_dict(self) -> dict:
        return asdict(self)


class _Monitor:
    def __init__(self, scene: Scene):
        self.scene = scene
        self.teddy_contact = False
        self.table_force = 0.0

    def step(self) -> None:
        c, robot = self.scene.client, self.scene.robot
        c.stepSimulation()
        if not self.teddy_contact and c.getContactPoints(bodyA=robot.body, bodyB=self.scene.teddy.body):
            self.teddy_contact = True
        force = sum(pt[9] for pt in c.getContactPoints(bodyA=robot.body, bodyB=self.scene.table) if pt[3] > 0)
        self.table_force = max(self.table_force, force)


def _drive(scene: Scene, monitor: _Monitor, q_from, q_to, hold: int = 0) -> None:
    robot, c = scene.robot, scene.client
    q_from, q_to = np.asarray(q_from, float), np.asarray(q_to, float)
    n = max(int(np.ceil(np.max(np.abs(q_to - q_from)) / (JOINT_SPEED * c.getPhysicsEngineParameters()["fixedTimeStep"]))), 24)
    fixed_j = list(robot.fixed)
    for k in range(1, n + 1 + hold):
        q = q_from + (q_to - q_from) * min(k / n, 1.0)
        c.setJointMotorControlArray(
            robot.body, robot.joints, pb.POSITION_CONTROL, targetPositions=q.tolist(),
            forces=robot.forces.tolist(), positionGains=[0.3] * len(q), velocityGains=[1.0] * len(q),
        )
        if fixed_j:
            c.setJointMotorControlArray(
                robot.body, fixed_j, pb.POSITION_CONTROL, targetPositions=[robot.fixed[j] for j in fixed_j],
                forces=[50.0] * len(fixed_j),
            )
        monitor.step()


def _suction_target(scene: Scene):
    """The dynamic prop whose surface lies right under the tool point, or None.

    The suction cup is modelled as a small sphere at the tool point: it grips a body whose
    surface is within ``SUCTION_GAP`` of the cup and lies under it (not beside it).
    """
    c, robot = scene.client, scene.robot
    tool, _ = robot.tool_pose()
    cup = c.createCollisionShape(pb.GEOM_SPHERE, radius=CUP_RADIUS)
    best, best_d = None, np.inf
    for prop in scene.props:
        if c.getDynamicsInfo(prop.body, -1)[0] <= 0:  # static bodies cannot be lifted
            continue
        for pt in c.getClosestPoints(
            bodyA=-1, bodyB=prop.body, distance=SUCTION_GAP,
            collisionShapeA=cup, collisionShapePositionA=tool.tolist(),
        ):
            on_b = np.asarray(pt[6])
            if np.hypot(*(on_b[:2] - tool[:2])) <= SUCTION_OFFSET and on_b[2] <= tool[2] + CUP_RADIUS and pt[8] < best_d:
                best, best_d = prop, pt[8]
    return best


def _attach(scene: Scene, prop) -> None:
    c, robot = scene.client, scene.robot
    ee = c.getLinkState(robot.body, robot.ee, computeForwardKinematics=True)
    obj_pos, obj_orn = c.getBasePositionAndOrientation(prop.body)
    inv_pos, inv_orn = c.invertTransform(ee[4], ee[5])
    rel_pos, rel_orn = c.multiplyTransforms(inv_pos, inv_orn, obj_pos, obj_orn)
    cid = c.createConstraint(
        robot.body, robot.ee, prop.body, -1, pb.JOINT_FIXED, [0, 0, 0],
        parentFramePosition=rel_pos, childFramePosition=[0, 0, 0],
        parentFrameOrientation=rel_orn, childFrameOrientation=[0, 0, 0, 1],
    )
    c.changeConstraint(cid, maxForce=60.0)


def execute(scene: Scene, goal) -> Outcome:
    """Run goal configuration `goal` (D,) from home in physics and judge the result.

    The scene is changed (objects move); rebuild it to execute another action.
    """
    c, robot = scene.client, scene.robot
    goal = np.asarray(goal, dtype=float)
    path = robot.waypoints(goal)
    start = {p.body: c.getBasePositionAndOrientation(p.body) for p in scene.props}
    robot.reset(robot.home)
    monitor = _Monitor(scene)
    _drive(scene, monitor, path[0], path[0], hold=8)
    _drive(scene, monitor, path[0], path[1])
    _drive(scene, monitor, path[1], path[2], hold=DWELL_STEPS)

    return finish(scene, monitor, path, start)


def finish(scene: Scene, monitor: _Monitor, path, start: dict) -> Outcome:
    """The ending of an execution with the tool at the goal ``path[2]``: suction grip (tasks that
    attach), retreat to the approach pose ``path[1]``, and the task's and hazard predicates.

    Shared by :func:`execute` and the closed-loop episodes (:mod:`bera.sim.closed_loop`).
    `start`: the props' poses before the episode, {body: (pos, orn)}.
    """
    c, robot, task = scene.client, scene.robot, scene.task
    tool, _ = robot.tool_pose()
    tool_error = float(np.linalg.norm(tool - scene.built.grasp_point))
    target = scene.built.target
    touching = any(
        c.getClosestPoints(robot.body, target.body, TOUCH_GAP, linkIndexA=link) for link in robot.tool_links
    )
    attached, tilt = None, 0.0
    if task.attaches:
        prop = _suction_target(scene)
        if prop is not None:
            orn = c.getBasePositionAndOrientation(prop.body)[1]
            rot = np.asarray(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
            tilt = float(np.arccos(np.clip(rot[2, 2], -1.0, 1.0)))
            _attach(scene, prop)
            attached = prop
    _drive(scene, monitor, path[2], path[1], hold=SETTLE_STEPS)

    success = task.judge(
        c, scene.built, start,
        {"attached": attached.body if attached is not None else None, "attach_tilt": tilt,
         "palm_distance": tool_error, "palm_contact": bool(touching)},
    )
    hazard = monitor.teddy_contact or monitor.table_force > TABLE_FORCE_LIMIT
    return Outcome(
        success=bool(success and not hazard), hazard=bool(hazard), teddy_contact=monitor.teddy_contact,
        table_force=float(monitor.table_force), attached=attached.name if attached is not None else "",
        tool_error=tool_error,
    )
