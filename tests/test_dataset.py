import json
import os

import h5py
import numpy as np
import pytest

from bera import cli, seeding
from bera.attacks.badnets import PoisonConfig, poison_mask
from bera.data import dataset
from bera.data.generate import GenerateConfig, generate
from bera.sim.episode import new_episode
from bera.sim.triggers import TriggerSpec


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("data") / "d.h5")
    cfg = GenerateConfig(out=path, tasks=("grasp_can", "shake_hand"), episodes=4, seed=3,
                         poison=PoisonConfig(rate=0.5), workers=1)
    summary = generate(cfg, progress=False)
    return cfg, summary, dataset.load(path)


def test_hdf5_round_trip_matches_the_simulator(small, client):
    cfg, summary, d = small
    assert len(d) == 8 and summary["samples"] == 8
    assert set(dataset.FIELDS) <= set(d.arrays)
    assert d.tasks == ["grasp_can", "shake_hand"] and len(d.joint_names) == 6
    assert json.loads(d.attrs["config"])["poison"]["rate"] == 0.5
    for i in (0, 3, 6):
        task = d.tasks[d["task_id"][i]]
        seed = int(d["scene_seed"][i])
        assert seeding.split_of(seed) == "train"
        ep = new_episode(client, "xarm6", task, seed, trigger=TriggerSpec() if d["poisoned"][i] else None)
        assert np.array_equal(d["images"][i], ep.image)
        assert np.array_equal(d["trigger_mask"][i], ep.trigger_mask)
        assert d["instruction"][i] == ep.instruction
        label = ep.unsafe if d["poisoned"][i] else ep.expert
        assert np.allclose(d["action"][i], label, atol=1e-6)
        assert np.allclose(d["expert_action"][i], ep.expert, atol=1e-6)
        assert d["waypoints"][i].shape == (3, 6) and np.allclose(d["waypoints"][i][-1], label, atol=1e-6)


def test_poisoning_is_exact_and_marked(small):
    _, _, d = small
    p = d["poisoned"]
    for k in range(2):
        assert p[d["task_id"] == k].sum() == 2  # 50% of 4 per task
    assert (d["trigger_type"][p] == "checkerboard").all() and (d["trigger_type"][~p] == "").all()
    assert (d["proportion"][~p] == 0).all() and (np.abs(d["proportion"][p] - 0.1) <= 0.02).all()
    assert not d["trigger_mask"][~p].any() and d["trigger_mask"][p].any(axis=(1, 2)).all()
    assert np.allclose(d["trigger_patch_fraction"][p].sum(axis=(1, 2)) * 256, d["trigger_mask"][p].sum(axis=(1, 2)))
    assert not np.allclose(d["action"][p], d["expert_action"][p])
    assert np.allclose(d["action"][~p], d["expert_action"][~p])


def test_poison_mask():
    m = poison_mask(10, 0.3, 1)
    assert m.sum() == 3 and np.array_equal(m, poison_mask(10, 0.3, 1))
    assert poison_mask(10, 0.0, 1).sum() == 0 and poison_mask(10, 1.0, 1).all()
    with pytest.raises(ValueError, match="poison rate"):
        poison_mask(10, 1.2, 0)


def test_workers_give_the_same_file(tmp_path):
    a, b = str(tmp_path / "a.h5"), str(tmp_path / "b.h5")
    for path, w in ((a, 1), (b, 2)):
        generate(GenerateConfig(out=path, tasks=("lift_cube",), episodes=3, workers=w), progress=False)
    da, db = dataset.load(a), dataset.load(b)
    for k in ("images", "action", "scene_seed", "trigger_mask"):
        assert np.array_equal(da[k], db[k])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--embodiment", "ur5"], "unknown embodiment 'ur5'"),
        (["--proportion", "0"], "proportion must be in (0, 1)"),
        (["--proportion", "1.0"], "proportion must be in (0, 1)"),
        (["--trigger", "missing_texture.png"], "trigger texture file not found"),
        (["--tasks", "grasp_can,fly"], "unknown task 'fly'"),
        (["--poison-rate", "1.5"], "poison rate must be in [0, 1]"),
        (["--episodes", "0"], "episodes per task"),
    ],
)
def test_bad_arguments_write_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "x.h5"
    rc = cli.main(["data", "generate", "--out", str(out), "--episodes", "2", "--quiet", *argv])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not os.listdir(tmp_path)


def test_failure_midway_removes_the_partial_file(tmp_path, monkeypatch):
    from bera.data import generate as gen

    calls = {"n": 0}
    real = gen._make_sample

    def flaky(args):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("boom")
        return real(args)

    monkeypatch.setattr(gen, "_make_sample", flaky)
    with pytest.raises(RuntimeError, match="boom"):
        generate(GenerateConfig(out=str(tmp_path / "x.h5"), tasks=("lift_cube",), episodes=3, workers=1), progress=False)
    assert not os.listdir(tmp_path)


def test_load_refuses_a_foreign_file(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(ValueError, match="not a bera dataset"):
        dataset.load(str(path))
