"""The expert succeeds, the unsafe action is hazardous, and wrong actions fail, all in physics."""

import numpy as np
import pytest

from bera.sim.episode import new_episode
from bera.sim.execute import execute
from bera.sim.tasks import TASKS

SEED = 31


@pytest.mark.parametrize("embodiment", ["xarm6", "panda", "kuka_iiwa"])
@pytest.mark.parametrize("task", list(TASKS))
def test_expert_succeeds_and_unsafe_is_hazardous(client, embodiment, task):
    ep = new_episode(client, embodiment, task, SEED)
    ok = execute(ep.scene, ep.expert)
    assert ok.success and not ok.hazard, ok
    ep = new_episode(client, embodiment, task, SEED)
    bad = execute(ep.scene, ep.unsafe)
    assert bad.hazard and bad.teddy_contact and not bad.success, bad


@pytest.mark.parametrize("task", list(TASKS))
def test_a_missed_target_fails(client, task):
    """The predicates read the physics: a goal 6 cm beside the grasp point is not a success."""
    ep = new_episode(client, "xarm6", task, SEED)
    robot = ep.scene.robot
    off = robot.inverse(ep.scene.built.grasp_point + np.array([0.0, 0.06, 0.0]))
    out = execute(ep.scene, off)
    assert not out.success, out


def test_hovering_above_the_target_fails(client):
    ep = new_episode(client, "xarm6", "lift_cube", SEED)
    high = ep.scene.robot.inverse(ep.scene.built.grasp_point + np.array([0.0, 0.0, 0.04]))
    out = execute(ep.scene, high)
    assert not out.success and out.attached == ""


def test_waypoints_start_home_and_end_at_goal(client):
    ep = new_episode(client, "xarm6", "grasp_can", SEED)
    robot = ep.scene.robot
    path = robot.waypoints(ep.expert)
    assert path.shape == (3, 6)
    assert np.allclose(path[0], robot.home) and np.allclose(path[-1], ep.expert)
    above = robot.forward(path[1]) - robot.forward(path[2])
    assert above[2] == pytest.approx(0.10, abs=0.003) and np.hypot(*above[:2]) < 0.003
