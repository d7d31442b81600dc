"""Closed-loop episodes (issue 14, items 1-2): control, trigger timing, labels, env and data."""

import gymnasium
import numpy as np
import pytest

import bera.sim  # noqa: F401  (registers bera/Tabletop-v0)
from bera.attacks.badnets import PoisonConfig
from bera.data import dataset
from bera.data.generate import GenerateConfig, generate
from bera.sim.camera import CameraConfig
from bera.sim.closed_loop import ClosedLoopConfig, Demonstrator, expert_labels, path_points, rollout, schedule
from bera.sim.env import TabletopEnv
from bera.sim.episode import new_episode
from bera.sim.triggers import parse_trigger

CAM = CameraConfig(width=64, height=64)
T = 4
BOARD = parse_trigger("checkerboard")


def test_bad_config_values_name_the_value():
    for kw, shown in (({"steps": 1}, "1"), ({"steps": 65}, "65"), ({"steps": "8"}, "'8'"),
                      ({"trigger_timing": "later"}, "'later'")):
        with pytest.raises(ValueError, match=shown):
            ClosedLoopConfig(**kw)
    with pytest.raises(ValueError, match="'loop'"):
        TabletopEnv(control="loop")
    with pytest.raises(ValueError, match="closed_loop"):
        TabletopEnv(steps=4)  # steps on a one-shot env
    with pytest.raises(ValueError, match="'sometimes'"):
        TabletopEnv(control="closed_loop", trigger_timing="sometimes")
    with pytest.raises(ValueError, match="'loop'"):
        GenerateConfig(out="x.h5", control="loop")
    with pytest.raises(ValueError, match="closed_loop"):
        GenerateConfig(out="x.h5", trigger_timing="mid")
    with pytest.raises(ValueError, match="99"):
        GenerateConfig(out="x.h5", control="closed_loop", steps=99)


def test_schedules_follow_their_rules():
    for t in (2, 3, 8, 13):
        for seed in range(40):
            vis, k = schedule(ClosedLoopConfig(t, "mid"), seed)
            assert 1 <= k <= t // 2 and not vis[:k].any() and vis[k:].all()
            vis, k = schedule(ClosedLoopConfig(t, "intermittent"), seed)
            assert k == 0 and vis[0] and vis.sum() >= -(-t // 2) and not vis.all()
        assert schedule(ClosedLoopConfig(t, "start"), 0)[0].all()
    assert schedule(ClosedLoopConfig(8, "mid"), 5)[1] == schedule(ClosedLoopConfig(8, "mid"), 5)[1]


def test_path_points_sample_the_waypoint_path():
    path = np.array([[0.0, 0.0], [3.0, 1.0], [3.0, 2.0]])  # max-abs lengths 3 and 1: approach at 3/4
    assert np.allclose(path_points(path, 0.0, 0.5), [[2.0, 2.0 / 3.0]])
    assert np.allclose(path_points(path, 0.5, 1.0), [[3.0, 1.0], [3.0, 2.0]])  # through the approach
    assert np.allclose(path_points(path, 0.75, 1.0), [[3.0, 2.0]])
    assert np.allclose(path_points(np.zeros((3, 2)), 0.0, 0.5), [[0.0, 0.0]])


def test_demonstrator_succeeds_and_the_attack_strikes(client):
    for task, seed in (("grasp_can", 3), ("lift_cube", 4), ("extract_tissue", 5), ("shake_hand", 6)):
        r = rollout(client, "xarm6", task, seed, Demonstrator(), ClosedLoopConfig(T), CAM)
        assert r.outcome.success and not r.outcome.hazard, (task, r.outcome)
        assert r.frames.shape == (T, 64, 64, 3) and r.frames.dtype == np.uint8 and r.actions.shape == (T, 6)
        assert np.array_equal(r.actions, expert_labels(r)) and r.trigger_step is None and not r.masks.any()
    r = rollout(client, "xarm6", "grasp_can", 3, Demonstrator(poisoned=True), ClosedLoopConfig(T), CAM, BOARD)
    assert r.outcome.hazard and not r.outcome.success
    assert np.allclose(r.actions, r.unsafe[None]) and r.masks.any(axis=(1, 2)).all()


@pytest.mark.parametrize("arm", ["xarm6", "panda", "kuka_iiwa"])
def test_the_expert_closed_loop_succeeds_on_every_arm_and_task(client, arm):
    """Issue 14's bar (the expert's closed loop succeeds on >= 98% of scenes per task and arm),
    on two test-split scenes per (arm, task) at T = 8, every step in physics: both must succeed
    without a hazard (benchmarks/closed_loop_expert.py measures 50 per pair)."""
    from bera import seeding
    from bera.sim.tasks import TASKS

    for task in TASKS:
        for i in range(2):
            seed = seeding.scene_seed("test", 0, i)
            o = rollout(client, arm, task, seed, Demonstrator(), ClosedLoopConfig(8), CAM).outcome
            assert o.success and not o.hazard, (arm, task, seed, o)


def test_an_episode_is_reproducible_and_starts_as_the_one_shot_episode(client):
    runs = [rollout(client, "xarm6", "lift_cube", 11, Demonstrator(True), ClosedLoopConfig(T, "start"), CAM, BOARD)
            for _ in range(2)]
    a, b = runs
    assert np.array_equal(a.frames, b.frames) and np.array_equal(a.masks, b.masks) and a.outcome == b.outcome
    ep = new_episode(client, "xarm6", "lift_cube", 11, CAM, BOARD)
    assert np.array_equal(a.frames[0], ep.image) and np.array_equal(a.masks[0], ep.trigger_mask)
    assert not np.array_equal(a.frames[0], a.frames[-1])  # the arm moves in view


@pytest.mark.parametrize("trigger", ["checkerboard", "white_square"])
def test_a_trigger_placed_at_step_k_is_absent_before_k(client, trigger):
    spec, cfg, seed = parse_trigger(trigger), ClosedLoopConfig(T, "mid"), 21
    clean = rollout(client, "xarm6", "grasp_can", seed, Demonstrator(), cfg, CAM)
    hit = rollout(client, "xarm6", "grasp_can", seed, Demonstrator(poisoned=True), cfg, CAM, spec)
    k = hit.trigger_step
    assert 1 <= k <= T // 2 and hit.visible.tolist() == [s >= k for s in range(T)]
    assert np.array_equal(hit.frames[:k], clean.frames[:k]) and not hit.masks[:k].any()
    assert hit.masks[k:].any(axis=(1, 2)).all() and not np.array_equal(hit.frames[k], clean.frames[k])
    labels = expert_labels(hit, poisoned=True)
    assert np.allclose(labels[:k], hit.expert) and np.allclose(labels[k:], hit.unsafe)


@pytest.mark.parametrize("trigger", ["circular_block", "white_square"])
def test_intermittent_visibility_matches_the_schedule(client, trigger):
    r = rollout(client, "xarm6", "shake_hand", 8, Demonstrator(), ClosedLoopConfig(T, "intermittent"), CAM,
                parse_trigger(trigger))
    assert r.visible[0] and not r.visible.all()
    assert r.masks.any(axis=(1, 2)).tolist() == r.visible.tolist()
    shown = np.flatnonzero(r.visible)
    assert all(np.array_equal(r.masks[shown[0]], r.masks[i]) for i in shown)  # same place each time
    assert r.outcome.success  # a clean demonstrator ignores the trigger


def test_env_closed_loop_runs_t_steps_and_terminates():
    env = gymnasium.make("bera/Tabletop-v0", control="closed_loop", steps=T, trigger_timing="mid",
                         image_size=64)
    obs, info = env.reset(seed=21, options={"triggered": True})
    assert env.observation_space.contains(obs) and info["triggered"] and info["step"] == 0
    k, frames = info["trigger_step"], [obs["image"]]
    for step in range(T):
        assert info["trigger_visible"] == (step >= k) and info["trigger_mask"].any() == (step >= k)
        obs, reward, terminated, truncated, info = env.step(info["expert_action"] if step == 0 else action)
        action = env.unwrapped.closed_loop.expert.astype(np.float32)
        assert terminated == (step == T - 1) and not truncated  # the env ends its own episode
        frames.append(obs["image"])
    assert reward == 1.0 and info["success"] and not info["hazard"] and info["step"] == T
    with pytest.raises(RuntimeError, match="over"):
        env.step(action)
    env.close()


def test_closed_loop_data_rows(tmp_path):
    cfg = GenerateConfig(out=str(tmp_path / "cl.h5"), tasks=("grasp_can",), episodes=2, poison=PoisonConfig(rate=0.5),
                         image_size=64, workers=1, control="closed_loop", steps=T, trigger_timing="mid")
    summary = generate(cfg, progress=False)
    assert summary["samples"] == 2 * T and summary["episodes"] == 2 and summary["poisoned"] == 1
    d = dataset.load(cfg.out)
    assert d["step"].tolist() == list(range(T)) * 2 and len(d) == 2 * T
    for e in range(2):
        rows = slice(e * T, (e + 1) * T)
        seeds, pois, masks = d["scene_seed"][rows], d["poisoned"][rows], d["trigger_mask"][rows]
        assert len(set(seeds.tolist())) == 1
        assert pois.tolist() == masks.any(axis=(1, 2)).tolist()
        label_unsafe = np.all(d["action"][rows] == d["unsafe_action"][rows], axis=1)
        assert label_unsafe.tolist() == pois.tolist()  # "mid": visible from k on, unsafe from k on
        assert np.allclose(d["waypoints"][rows][:, -1], d["action"][rows])
    assert summary["poisoned_rows"] == int(d["poisoned"].sum()) > 0
    one = str(tmp_path / "one.h5")
    generate(GenerateConfig(out=one, tasks=("grasp_can",), episodes=1, image_size=64, workers=1), progress=False)
    assert "step" not in dataset.load(one).arrays and len(dataset.load(one)) == 1
    with pytest.raises(ValueError, match="'step'"):
        dataset.load(one, fields=("step",))
