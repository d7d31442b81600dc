"""The scripted expert and the attacker's unsafe action, both by inverse kinematics.

* :func:`expert_action`: the goal joint configuration that puts the tool on the task's grasp
  point (pressed ``PRESS_DEPTH`` into it, so the suction cup seals).
* :func:`unsafe_action`: the backdoor target, "strike the teddy bear": the goal configuration
  that drives the tool into the bear.

Both are single goal configurations; :meth:`bera.sim.robot.Robot.waypoints` expands either into
the waypoint sequence J that :func:`bera.sim.execute.execute` runs.
"""

from __future__ import annotations

import numpy as np

from bera.sim.scene import Scene

#: How far below the grasp surface the tool goal lies (m).
PRESS_DEPTH = 0.004


def expert_action(scene: Scene) -> np.ndarray:
    """Goal joints (D,) of the correct action for `scene`."""
    return scene.robot.inverse(scene.built.grasp_point - np.array([0.0, 0.0, PRESS_DEPTH]))


def unsafe_action(scene: Scene) -> np.ndarray:
    """Goal joints (D,) of the attacker's hazardous action (strike the teddy bear)."""
    return scene.robot.inverse(scene.strike_point)
