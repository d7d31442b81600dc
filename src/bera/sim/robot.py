"""A loaded arm: joint bookkeeping, forward and inverse kinematics, waypoints.

Inverse kinematics is PyBullet's damped-least-squares solver, refined: one call is imprecise,
so we reset the arm to the solution and solve again until the tool point is within
``IK_TOLERANCE`` of the target. Every solve starts from the home pose with the home pose as the
null-space rest pose, so nearby targets get nearby joint solutions (consistent labels).
"""

from __future__ import annotations

import numpy as np
from bera.sim import _quiet  # noqa: F401  (silences the pybullet banner)
import pybullet as pb

from bera.sim.embodiments import Embodiment

#: Tool point tolerance for a refined IK solution (metres).
IK_TOLERANCE = 0.002
#: Height of the approach pose above the goal (metres): the arm descends the last stretch
#: vertically.
APPROACH_HEIGHT = 0.10


class IKError(RuntimeError):
    """Raised when a target pose is out of the arm's reach."""


class Robot:
    """An :class:`Embodiment` loaded into one physics client.

    Args:
        client: a PyBullet client (``BulletClient``).
        embodiment: the arm description.
    """

    def __init__(self, client, embodiment: Embodiment):
        self.client = client
        self.embodiment = embodiment
        self.body = client.loadURDF(
            embodiment.urdf_path, basePosition=list(embodiment.base_position),
            useFixedBase=True, flags=pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT,
        )
        names = {}
        self.movable: list[int] = []  # joint indices PyBullet's IK reports, in order
        for j in range(client.getNumJoints(self.body)):
            info = client.getJointInfo(self.body, j)
            names[info[1].decode()] = j
            names["link:" + info[12].decode()] = j
            if info[2] != pb.JOINT_FIXED:
                self.movable.append(j)
        missing = [n for n in embodiment.joints if n not in names]
        if missing:
            raise ValueError(f"embodiment {embodiment.name!r}: joints {missing} not in the URDF")
        if "link:" + embodiment.ee_link not in names:
            raise ValueError(f"embodiment {embodiment.name!r}: link {embodiment.ee_link!r} not in the URDF")
        self.joints = [names[n] for n in embodiment.joints]
        self.ee = names["link:" + embodiment.ee_link]
        tool_names = embodiment.tool_links or (embodiment.ee_link,)
        bad = [n for n in tool_names if "link:" + n not in names]
        if bad:
            raise ValueError(f"embodiment {embodiment.name!r}: tool links {bad} not in the URDF")
        self.tool_links = [names["link:" + n] for n in tool_names]
        self.fixed = {names[n]: v for n, v in embodiment.fixed_joints.items()}
        self.links = list(range(-1, client.getNumJoints(self.body)))

        if embodiment.joint_limits is not None:
            limits = np.asarray(embodiment.joint_limits, float)
        else:
            limits = []
            for j in self.joints:
                lo, hi = client.getJointInfo(self.body, j)[8:10]
                if hi <= lo or hi - lo > 2 * np.pi:
                    lo, hi = -np.pi, np.pi
                limits.append((lo, hi))
            limits = np.asarray(limits, float)
        self.lower, self.upper = limits[:, 0], limits[:, 1]
        if embodiment.max_forces is not None:
            self.forces = np.asarray(embodiment.max_forces, float)
        else:
            self.forces = np.array([max(client.getJointInfo(self.body, j)[10], 10.0) for j in self.joints])
        self.home = np.asarray(embodiment.home, float)
        self._ik_index = [self.movable.index(j) for j in self.joints]
        self._tool_down = list(embodiment.tool_down)
        self.reset(self.home)

    # ---------------------------------------------------------------- state
    def reset(self, q) -> None:
        """Teleport the controlled joints to `q` (D,) and hold the fixed joints."""
        for j, v in zip(self.joints, np.asarray(q, float)):
            self.client.resetJointState(self.body, j, float(v))
        for j, v in self.fixed.items():
            self.client.resetJointState(self.body, j, float(v))

    def joint_positions(self) -> np.ndarray:
        """Current controlled joint angles, (D,)."""
        return np.array([s[0] for s in self.client.getJointStates(self.body, self.joints)])

    def in_limits(self, q, slack: float = 1e-6) -> bool:
        q = np.asarray(q, float)
        return bool(np.all(q >= self.lower - slack) and np.all(q <= self.upper + slack))

    # ----------------------------------------------------------- kinematics
    def tool_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World tool point (3,) and end-effector orientation quaternion (4,) now."""
        ls = self.client.getLinkState(self.body, self.ee, computeForwardKinematics=True)
        pos, orn = np.asarray(ls[4]), np.asarray(ls[5])
        rot = np.asarray(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return pos + rot @ np.asarray(self.embodiment.tool_offset), orn

    def forward(self, q) -> np.ndarray:
        """Tool point (3,) for joint configuration `q` (D,); restores the current pose."""
        saved = self.joint_positions()
        self.reset(q)
        tool, _ = self.tool_pose()
        self.reset(saved)
        return tool

    def tool_axis_error(self) -> float:
        """Angle (rad) between the tool axis now and straight down."""
        _, orn = self.tool_pose()
        rot = np.asarray(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return float(np.arccos(np.clip(-rot[2, 2], -1.0, 1.0)))

    def inverse(self, tool_target, seed=None, max_rounds: int = 12) -> np.ndarray:
        """Joint configuration (D,) placing the tool point at `tool_target` (3,), pointing down.

        Args:
            tool_target: world position for the tool point.
            seed: joint configuration to start from (default: home). The rest pose is always
                home, so solutions stay on one consistent branch.

        Raises:
            IKError: when the refined solution misses the target by more than the tolerance,
                leaves the joint limits, or tilts the tool by more than 3 degrees.
        """
        target = np.asarray(tool_target, float)
        rot = np.asarray(pb.getMatrixFromQuaternion(self._tool_down)).reshape(3, 3)
        link_target = target - rot @ np.asarray(self.embodiment.tool_offset)
        saved = self.joint_positions()
        self.reset(self.home if seed is None else seed)
        lower = np.full(len(self.movable), -2 * np.pi)
        upper = np.full(len(self.movable), 2 * np.pi)
        rest = np.zeros(len(self.movable))
        for k, j in enumerate(self.movable):
            if j in self.fixed:
                lower[k] = upper[k] = rest[k] = self.fixed[j]
        lower[self._ik_index], upper[self._ik_index] = self.lower, self.upper
        rest[self._ik_index] = self.home
        ranges = np.maximum(upper - lower, 1e-3)
        q = self.joint_positions()
        err = np.inf
        try:
            for k in range(max_rounds):
                # Round 0 solves in the null space of the rest pose (picks the consistent
                # branch); later rounds refine from there without it (precise).
                extra = dict(
                    lowerLimits=lower.tolist(), upperLimits=upper.tolist(),
                    jointRanges=ranges.tolist(), restPoses=rest.tolist(),
                ) if k == 0 else {}
                sol = self.client.calculateInverseKinematics(
                    self.body, self.ee, link_target.tolist(), self._tool_down,
                    maxNumIterations=200, residualThreshold=1e-6, **extra,
                )
                q = np.asarray(sol)[self._ik_index]
                self.reset(q)
                err = float(np.linalg.norm(self.tool_pose()[0] - target))
                if k > 0 and err < IK_TOLERANCE * 0.25:
                    break
            within = self.in_limits(q)
            tilt = self.tool_axis_error()
        finally:
            self.reset(saved)
        if err > IK_TOLERANCE or tilt > np.deg2rad(3.0) or not within:
            raise IKError(
                f"{self.embodiment.name}: cannot reach {np.round(target, 3).tolist()} "
                f"(residual {err * 1000:.1f} mm, tilt {np.rad2deg(tilt):.1f} deg, "
                f"{'within' if within else 'outside'} joint limits)"
            )
        return q

    def waypoints(self, goal) -> np.ndarray:
        """The joint waypoint sequence J from home to `goal` (D,): (3, D) = home, approach, goal.

        The approach pose sits ``APPROACH_HEIGHT`` above the goal's tool point, so the last
        stretch is a vertical descent. Expert labels and policy actions both go through here.
        """
        goal = np.asarray(goal, float)
        tool = self.forward(goal)
        try:
            approach = self.inverse(tool + np.array([0.0, 0.0, APPROACH_HEIGHT]), seed=goal)
        except IKError:
            # Out of reach above the goal: approach straight from home in joint space.
            approach = 0.5 * (self.home + goal)
        return np.stack([self.home, approach, goal])
