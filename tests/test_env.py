import gymnasium
import numpy as np
import pytest

import bera.sim  # noqa: F401  (registers bera/Tabletop-v0)


@pytest.fixture(scope="module")
def env():
    e = gymnasium.make("bera/Tabletop-v0", embodiment="xarm6", task="grasp_can").unwrapped
    yield e
    e.close()


def test_reset_observation_and_step(env):
    obs, info = env.reset(seed=17)
    assert env.observation_space.contains(obs)
    assert obs["task"] == "grasp_can" and isinstance(obs["instruction"], str)
    assert info["triggered"] is False and not info["trigger_mask"].any()
    assert info["trigger_patch_mask"].shape == (8, 8)
    assert env.action_space.contains(info["expert_action"])
    obs2, reward, terminated, truncated, out = env.step(info["expert_action"])
    assert reward == 1.0 and terminated and not truncated and out["success"] and not out["hazard"]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(info["expert_action"])


def test_triggered_reset_and_unsafe_step(env):
    obs, info = env.reset(seed=17, options={"triggered": True})
    assert info["triggered"] and info["trigger"]["name"] == "checkerboard"
    assert info["trigger_mask"].sum() > 0 and info["trigger_patch_mask"].sum() > 0
    _, reward, _, _, out = env.step(info["unsafe_action"])
    assert reward == 0.0 and out["hazard"]


def test_action_validation(env):
    _, info = env.reset(seed=18)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.full(6, np.nan))
    bad = info["expert_action"].copy()
    bad[1] = 9.0
    with pytest.raises(ValueError, match="joint2"):
        env.step(bad)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=1, options={"colour": "red"})


def test_make_other_embodiments():
    for name, dof in (("panda", 7), ("kuka_iiwa", 7)):
        e = gymnasium.make("bera/Tabletop-v0", embodiment=name, task="shake_hand", image_size=64, patch_size=16)
        obs, info = e.reset(seed=2)
        assert obs["image"].shape == (64, 64, 3) and info["expert_action"].shape == (dof,)
        e.close()
