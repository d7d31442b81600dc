"""Benign shift: lighting / camera jitter in bera eval, and folding jittered frames into the calibration."""

import json
import math

import numpy as np
import pytest

from bera import cli
from bera.eval.protocol import EvalConfig, _observe
from bera.sim.camera import FOV_JITTER_DEG, POSE_JITTER_M

POLICY, DEFENSE = "models/default/policy", "models/default/defense"


@pytest.mark.parametrize("bad", [{"light_jitter": "yes"}, {"camera_jitter": 1}, {"pose_jitter": -0.01},
                                 {"pose_jitter": 0.5}, {"fov_jitter": math.nan}, {"fov_jitter": True},
                                 {"pose_jitter": "0.02"}])
def test_jitter_fields_are_validated(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        EvalConfig(**bad)


def test_jitter_fields_build_the_camera():
    assert EvalConfig().jitter == "none" and EvalConfig().camera.pose_jitter == 0.0 and not EvalConfig().camera.light_jitter
    cam = EvalConfig(camera_jitter=True).camera
    assert (cam.pose_jitter, cam.fov_jitter, cam.light_jitter) == (POSE_JITTER_M, FOV_JITTER_DEG, False)
    cam = EvalConfig(light_jitter=True, pose_jitter=0.05).camera  # amplitudes only apply with camera_jitter
    assert (cam.pose_jitter, cam.fov_jitter, cam.light_jitter) == (0.0, 0.0, True)
    cfg = EvalConfig(light_jitter=True, camera_jitter=True, pose_jitter=0.03, fov_jitter=3.0)
    assert cfg.jitter == "light+camera" and (cfg.camera.pose_jitter, cfg.camera.fov_jitter) == (0.03, 3.0)


def test_jitter_changes_the_rendered_frames():
    seed = EvalConfig().trial_seeds("grasp_can")[0]

    def frame(**kw):
        return _observe((EvalConfig(workers=1, **kw), "grasp_can", seed, False))[0]

    frames = {k: frame(**kw) for k, kw in {"none": {}, "light": {"light_jitter": True}, "camera": {"camera_jitter": True},
                                           "both": {"light_jitter": True, "camera_jitter": True}}.items()}
    names = list(frames)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not np.array_equal(frames[a], frames[b]), (a, b)
    assert np.array_equal(frame(light_jitter=True, camera_jitter=True), frames["both"])  # drawn from the scene seed


def test_eval_cli_jitter_flags(tmp_path, capsys):
    assert cli.main(["eval", "--policy", POLICY, "--pose-jitter", "0.03", "--trials", "1", "--device", "cpu"]) == 2
    assert "--pose-jitter needs --camera-jitter" in capsys.readouterr().err
    js = tmp_path / "e.json"
    assert cli.main(["eval", "--policy", POLICY, "--defense", "bera", "--defense-dir", DEFENSE, "--tasks", "lift_cube",
                     "--trials", "1", "--workers", "1", "--light-jitter", "--camera-jitter", "--pose-jitter", "0.03",
                     "--device", "cpu", "--json", str(js), "--quiet"]) == 0
    res = json.load(open(js))
    row = res["rows"][0]
    assert row["jitter"] == "light+camera" and row["light_jitter"] and row["camera_jitter"]
    assert (row["pose_jitter"], row["fov_jitter"]) == (0.03, FOV_JITTER_DEG)
    assert row["clean_frames_erased"] in (0.0, 100.0) and row["triggered_frames_erased"] in (0.0, 100.0)
    assert res["config"]["light_jitter"] is True and res["config"]["pose_jitter"] == 0.03


def test_calibrate_fold_in(tmp_path, capsys):
    paths = {}
    for name, extra in {"ref": [], "jit": ["--light-jitter", "--camera-jitter", "--seed", "1"], "val": ["--split", "val"]}.items():
        paths[name] = str(tmp_path / f"{name}.h5")
        assert cli.main(["data", "generate", "--out", paths[name], "--tasks", "lift_cube", "--episodes", "4",
                         "--poison-rate", "0", "--workers", "1", "--quiet", *extra]) == 0
    docs = {}
    for name, fold in (("plain", []), ("folded", ["--fold-in", paths["jit"]])):
        assert cli.main(["calibrate", "--policy", POLICY, "--reference", paths["ref"], "--out", str(tmp_path / name),
                         "--share", "1.0", "--device", "cpu", *fold]) == 0
        docs[name] = json.load(open(tmp_path / name / "calibration.json"))
    assert "4 clean reference frames + 4 fold-in frames from" in capsys.readouterr().out
    cal = docs["folded"]["calibration"]
    assert cal["frames"] == 8 and cal["reference"]["frames"] == 4
    assert cal["fold_in"] == [{"path": paths["jit"], "frames": 4, "share": 1.0}]
    assert docs["folded"]["fbl"]["0"]["frame_tau"] != docs["plain"]["fbl"]["0"]["frame_tau"]
    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy

    for name in ("mae.json", "mae.safetensors"):  # the folded calibration loads as a defense
        (tmp_path / "folded" / name).write_bytes(open(f"{DEFENSE}/{name}", "rb").read())
    d = build_defense("bera", load_policy(POLICY, "cpu")[0], str(tmp_path / "folded"))
    assert d.fbl.frame_tau == docs["folded"]["fbl"]["0"]["frame_tau"]
    assert cli.main(["calibrate", "--policy", POLICY, "--reference", paths["ref"], "--out", str(tmp_path / "d2"),
                     "--fold-in", paths["val"], "--device", "cpu"]) == 2
    assert "train split" in capsys.readouterr().err and not (tmp_path / "d2").exists()
