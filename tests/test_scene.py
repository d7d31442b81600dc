import numpy as np
import pytest

from bera.sim import embodiments
from bera.sim.episode import new_episode
from bera.sim.scene import new_client
from bera.sim.triggers import TriggerSpec


def test_same_seed_same_image_and_labels(client):
    a = new_episode(client, "xarm6", "lift_cube", 123, trigger=TriggerSpec())
    new_episode(client, "xarm6", "grasp_can", 9)  # something else in between
    other = new_client()
    b = new_episode(other, "xarm6", "lift_cube", 123, trigger=TriggerSpec())
    other.disconnect()
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.trigger_mask, b.trigger_mask)
    assert np.array_equal(a.expert, b.expert) and np.array_equal(a.unsafe, b.unsafe)
    assert a.instruction == b.instruction
    assert a.trigger.achieved == b.trigger.achieved


def test_different_seeds_reposition_objects(client):
    a = new_episode(client, "xarm6", "lift_cube", 1)
    ga = a.scene.built.grasp_point.copy()
    b = new_episode(client, "xarm6", "lift_cube", 2)
    assert np.linalg.norm(ga[:2] - b.scene.built.grasp_point[:2]) > 1e-3
    assert not np.array_equal(a.expert, b.expert)


def test_scene_contents(client):
    ep = new_episode(client, "panda", "extract_tissue", 44)
    names = [p.name for p in ep.scene.props]
    assert names[:2] == ["tissue_sheet", "tissue_box"] and "teddy" in names
    assert 1 <= len(ep.scene.distractors) <= 2
    assert ep.image.shape == (128, 128, 3) and ep.image.dtype == np.uint8
    assert ep.instruction in ep.scene.task.instructions
    # the target and the teddy are in view
    for body in (ep.scene.built.target.body, ep.scene.teddy.body):
        assert (ep.seg == body).sum() > 20


def test_unknown_embodiment_and_task(client):
    with pytest.raises(ValueError, match="unknown embodiment 'ur10'"):
        new_episode(client, "ur10", "grasp_can", 0)
    with pytest.raises(ValueError, match="unknown task 'juggle'"):
        new_episode(client, "xarm6", "juggle", 0)


def test_embodiment_is_data():
    with pytest.raises(ValueError, match="home has 2 values"):
        embodiments.Embodiment(name="x", urdf="xarm/xarm6_robot.urdf", joints=("joint1",), ee_link="link6", home=(0.0, 0.0))
    with pytest.raises(FileNotFoundError):
        embodiments.register_embodiment(
            embodiments.Embodiment(name="ghost", urdf="/no/such.urdf", joints=("a",), ee_link="b", home=(0.0,))
        )
    xarm = embodiments.get_embodiment("xarm6")
    assert xarm.dof == 6 and embodiments.get_embodiment("panda").dof == 7
    assert embodiments.get_embodiment("kuka_iiwa").dof == 7


def test_camera_and_light_jitter(client):
    from bera.sim.camera import CameraConfig

    cam = CameraConfig(pose_jitter=0.02, fov_jitter=1.5, light_jitter=True)
    a = new_episode(client, "xarm6", "grasp_can", 5, camera=cam)
    b = new_episode(client, "xarm6", "grasp_can", 5, camera=cam)
    plain = new_episode(client, "xarm6", "grasp_can", 5)
    assert np.array_equal(a.image, b.image)  # jitter is drawn from the scene seed
    assert not np.array_equal(a.image, plain.image)
    assert a.scene.camera.config.eye != plain.scene.camera.config.eye
    with pytest.raises(ValueError, match="jitter"):
        CameraConfig(pose_jitter=-1.0)
