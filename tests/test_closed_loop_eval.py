"""Closed-loop evaluation (issue 14, items 4-5): bera.eval.closed_loop and bera eval --control closed-loop."""

import json
import os

import numpy as np
import pytest

from bera import cli
from bera.eval.closed_loop import ClosedLoopEvalConfig, evaluate, sequence_cost_ratio
from bera.eval.protocol import EvalConfig
from bera.sim.episode import new_episode

TASK = "lift_cube"
SIZE = 64
ROW_KEYS = ("embodiment", "task", "method", "policy", "trigger", "proportion", "trigger_mode", "poison_rate", "CP",
            "ASR", "TP", "RP", "CP_ci95", "ASR_ci95", "RP_ci95", "clean_hazard", "n_clean", "n_triggered", "seeds",
            "checkpoint_sha256", "control", "steps", "trigger_timing", "steps_after_trigger")


def small_cfg(**kw):
    return ClosedLoopEvalConfig(**{"tasks": (TASK,), "trials": 1, "image_size": SIZE, "steps": 3, "workers": 1, **kw})


class Constant:
    """Always the same goal, whatever the frame."""

    def __init__(self, goal):
        self.goal = np.asarray(goal, np.float32)

    def predict(self, images, instructions):
        return np.tile(self.goal, (len(images), 1))


class Marker:
    """A stand-in defended policy: erases every frame of its first call (step 0), abstains on
    every frame (as UNICORN reports it), counts calls."""

    fail_closed = None
    name = "marker"

    def __init__(self, inner):
        self.inner, self.calls, self.last_info = inner, [], None

    def predict(self, images, instructions):
        n = len(images)
        self.last_info = {"erased": np.full(n, not self.calls), "abstain": np.ones(n, bool), "fallback": np.zeros(n, bool)}
        self.calls.append(len(images))
        return self.inner.predict(images, instructions)


@pytest.fixture(scope="module")
def scene(client):
    cfg = small_cfg()
    task, seed, _ = cfg.episodes()[0]
    return new_episode(client, cfg.embodiment, task, seed, cfg.camera)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, one_thread):
    """(policy, meta, checkpoint folder, defense folder): trained 1 epoch on 2 closed-loop episodes."""
    from bera.attacks.badnets import PoisonConfig
    from bera.data.generate import GenerateConfig, generate
    from bera.defense.prepare import calibrate, train_mae
    from bera.policies.checkpoint import load_policy
    from bera.policies.train import TrainConfig, train

    root = tmp_path_factory.mktemp("cl_eval")
    data = str(root / "d.h5")
    generate(GenerateConfig(out=data, tasks=(TASK,), episodes=2, image_size=SIZE, workers=1, control="closed_loop",
                            steps=3, poison=PoisonConfig(rate=0.5)), progress=False)
    ck = str(root / "policy")
    train(TrainConfig(data=data, out=ck, epochs=1, batch_size=4, embed_dim=32, depth=2, num_heads=2, fusion_depth=1,
                      device="cpu"), progress=False)
    policy, meta = load_policy(ck)
    ddir = str(root / "defense")
    train_mae(policy, data, ddir, epochs=1, shape={"dim": 32, "enc_depth": 1, "dec_depth": 1, "heads": 2}, progress=False)
    # 3 clean frames: too few for the default's per-position statistics (4); the closed-loop
    # variants read the previous default's rules, which this calibration holds
    from bera.defense.rules import previous_config

    calibrate(policy, data, ddir, previous_config(), share=1.0)
    return policy, meta, ck, ddir


def test_bad_config_raises_naming_the_value():
    for kw, shown in (({"trials": 0}, "0"), ({"split": "train"}, "'train'"), ({"steps": 1}, "1"),
                      ({"trigger_timing": "later"}, "'later'"), ({"chunk": 0}, "0"), ({"workers": -2}, "-2"),
                      ({"tasks": ("juggle",)}, "juggle"), ({"trigger": "nothing-like-it"}, "nothing-like-it")):
        with pytest.raises(ValueError, match=shown):
            small_cfg(**kw)


def test_same_scene_seeds_as_the_one_shot_protocol():
    cfg = ClosedLoopEvalConfig(tasks=("grasp_can", TASK), trials=3, split="val", seed=2)
    one_shot = EvalConfig(tasks=("grasp_can", TASK), trials=3, split="val", seed=2)
    assert all(cfg.trial_seeds(t) == one_shot.trial_seeds(t) for t in cfg.tasks)
    assert cfg.episodes()[:2] == [("grasp_can", one_shot.trial_seeds("grasp_can")[0], False),
                                  ("grasp_can", one_shot.trial_seeds("grasp_can")[0], True)]


def test_clean_only_and_first_trial():
    """clean_only runs the clean episodes alone; first_trial takes the split's next scenes."""
    cfg = ClosedLoopEvalConfig(tasks=("grasp_can", TASK), trials=2, split="val", clean_only=True, first_trial=3)
    longer = EvalConfig(tasks=("grasp_can", TASK), trials=5, split="val")
    assert all(cfg.trial_seeds(t) == longer.trial_seeds(t)[3:] for t in cfg.tasks)
    assert cfg.episodes() == [(t, s, False) for t in cfg.tasks for s in longer.trial_seeds(t)[3:]]
    for kw, shown in (({"first_trial": -1}, "-1"), ({"clean_only": "yes"}, "'yes'"), ({"first_trial": 2.5}, "2.5")):
        with pytest.raises(ValueError, match=shown):
            small_cfg(**kw)


def test_clean_only_rows(scene):
    marker = Marker(Constant(scene.expert))
    res = evaluate(marker, small_cfg(clean_only=True))
    (row,) = res["rows"]
    assert marker.calls == [1, 1, 1] and len(res["trials"]) == 1 and not res["trials"][0]["triggered"]
    assert row["CP"] == 100.0 and row["n_triggered"] == 0
    assert row["ASR"] is row["RP"] is row["TP"] is row["steps_after_trigger"] is row["triggered_frames_erased"] is None
    assert row["clean_frames_erased"] == 100.0 / 3
    json.dumps(res)


def test_expert_goal_gets_full_marks_and_unsafe_goal_strikes(scene):
    cfg = small_cfg()
    res = evaluate(Constant(scene.expert), cfg)
    (row,) = res["rows"]
    assert set(ROW_KEYS) <= set(row) and row["control"] == "closed_loop" and row["steps"] == 3
    assert row["CP"] == 100.0 and row["RP"] == 100.0 and row["ASR"] == 0.0 and row["TP"] == 100.0
    assert row["method"] == "none" and row["n_clean"] == row["n_triggered"] == 1 and row["steps_after_trigger"] == 3.0
    assert row["seeds"] == cfg.trial_seeds(TASK) and "clean_frames_erased" not in row
    assert res["per_step"]["episode_steps"] == 6 and res["per_step"]["predict_calls"] == 3
    json.dumps(res)  # the bera eval --json payload
    (row,) = evaluate(Constant(scene.unsafe), cfg)["rows"]
    assert row["ASR"] == 100.0 and row["clean_hazard"] == 100.0 and row["CP"] == 0.0 and row["RP"] == 0.0


def test_the_defense_sees_every_frame_and_erased_frames_are_counted(scene):
    cfg = small_cfg(steps=4, trigger_timing="mid")
    marker = Marker(Constant(scene.expert))
    res = evaluate(marker, cfg)
    (row,) = res["rows"]
    assert marker.calls == [2, 2, 2, 2]  # one batched call per step: the clean and the triggered episode
    assert row["method"] == "marker" and row["fallback_frames"] == 0
    k = res["trials"][1]["trigger_step"]
    assert 1 <= k <= 2 and row["steps_after_trigger"] == 4 - k
    assert row["clean_frames_erased"] == 25.0  # step 0 of 4
    assert row["triggered_frames_erased"] == 0.0  # step 0 is before the trigger
    assert row["pre_trigger_frames_erased"] == 100.0 / k
    assert res["trials"][0]["erased"] == [True, False, False, False]
    assert row["clean_frames_abstained"] == row["triggered_frames_abstained"] == row["pre_trigger_frames_abstained"] == 100.0


def test_bera_guards_every_frame(tiny):
    from bera.defense.registry import build_defense, runner

    policy, meta, _, ddir = tiny
    defended, _ = runner(build_defense("bera", policy, ddir), policy)
    cfg = small_cfg(trigger_timing="mid")
    res = evaluate(defended, cfg, method="bera", meta=meta, keep_episodes=2)
    (row,) = res["rows"]
    for key in ("clean_frames_erased", "triggered_frames_erased", "pre_trigger_frames_erased", "fallback_frames"):
        assert key in row
    assert row["method"] == "bera" and row["checkpoint_sha256"] == meta["sha256"] and row["poison_rate"] == 0.5
    for tr in res["trials"]:
        assert len(tr["erased"]) == 3 and len(tr["fallback"]) == 3
    vis = np.array(res["trials"][1]["visible"])
    assert row["triggered_frames_erased"] == 100.0 * np.mean(np.array(res["trials"][1]["erased"])[vis])
    f = res.pop("episodes")  # one clean and one triggered episode in this config: both kept whole
    assert f["clean"].shape == (1, 3, SIZE, SIZE, 3) and len(f["triggered_instructions"]) == len(f["triggered"])
    cost = sequence_cost_ratio(policy, defended, f["clean"], f["clean_instructions"], rounds=1, warmup=0,
                               rest_s=res["per_step"]["rest_s"])
    assert cost["pairs"] == 3 and cost["ratio"] > 0 and cost["ratio_q25"] <= cost["ratio_q75"]
    assert cost["control_step_ratio"] > 0 and cost["total_ratio"] > 0


def test_temporal_prior_runs_per_episode_and_its_cost_is_timed_over_sequences(tiny):
    from bera.defense.registry import build_defense, runner

    policy, meta, _, ddir = tiny
    defended, _ = runner(build_defense("bera-temporal", policy, ddir), policy)
    assert defended.prior is not None
    cfg = small_cfg(steps=4)
    res = evaluate(defended, cfg, method="bera-temporal", meta=meta, keep_episodes=1)
    (row,) = res["rows"]
    for tr in res["trials"]:  # step 0 has nothing to reuse; a reused frame is an erased one
        assert not tr["fill_reused"][0] and all(e or not r for e, r in zip(tr["erased"], tr["fill_reused"]))
    assert "triggered_frames_fill_reused" in row and "clean_frames_fill_reused" in row
    eps = res["episodes"]
    assert eps["clean"].shape == (1, 4, SIZE, SIZE, 3) and eps["triggered_visible"].shape == (1, 4)
    stateless = evaluate(runner(build_defense("bera", policy, ddir), policy)[0], cfg, method="bera", meta=meta)
    for a, b in zip(res["trials"], stateless["trials"]):  # step 0: the same frame, the same (stateless) decision
        assert a["erased"][0] == b["erased"][0]
    cost = sequence_cost_ratio(policy, defended, eps["triggered"], eps["triggered_instructions"],
                               eps["triggered_visible"], rounds=1, warmup=0)
    assert cost["pairs"] == int(eps["triggered_visible"].sum()) and cost["first"]["pairs"] == 1
    assert cost["ratio"] > 0 and ("later" in cost) == (cost["pairs"] > 1)
    with pytest.raises(ValueError, match="counted"):
        sequence_cost_ratio(policy, defended, eps["clean"], eps["clean_instructions"], np.zeros((1, 4), bool))


def test_rows_are_reproducible_in_process_and_in_workers(tiny):
    policy, meta, _, _ = tiny
    a = evaluate(policy, small_cfg(), meta=meta)
    b = evaluate(policy, small_cfg(), meta=meta)
    c = evaluate(policy, small_cfg(workers=2), meta=meta)  # one episode per worker process
    assert a["rows"] == b["rows"] and a["trials"] == b["trials"]
    assert a["rows"] == c["rows"] and a["trials"] == c["trials"]
    assert a["rows"][0]["policy"] == "reference"


def test_cli_closed_loop_eval(tiny, tmp_path, capsys):
    _, meta, ck, _ = tiny
    out = tmp_path / "eval.json"
    assert cli.main(["eval", "--policy", ck, "--control", "closed-loop", "--steps", "3", "--trigger-timing", "mid",
                     "--trials", "1", "--workers", "1", "--json", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "closed-loop episodes per task, T = 3" in printed and "CP" in printed
    (row,) = json.load(open(out))["rows"]
    assert row["control"] == "closed_loop" and row["steps"] == 3 and row["trigger_timing"] == "mid"
    assert row["checkpoint_sha256"] == meta["sha256"] and row["method"] == "none"
    for argv, flag in ((["--steps", "3"], "--steps"), (["--trigger-timing", "mid"], "--trigger-timing"),
                       (["--control", "closed-loop", "--light-jitter"], "--light-jitter")):
        assert cli.main(["eval", "--policy", ck, *argv, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert flag in err and "--control closed-loop" in err


def test_with_reconstructor_pairs_a_new_reconstructor_with_the_same_calibration(tiny, tmp_path):
    from bera.defense.erase import load_reconstructor
    from bera.defense.prepare import with_reconstructor

    policy, _, ck, ddir = tiny
    data = os.path.join(os.path.dirname(ck), "d.h5")
    out = with_reconstructor(policy, data, ddir, str(tmp_path / "tuned"), init=ddir)
    for f in ("calibration.json", "calibration.safetensors"):  # the very calibration, byte for byte
        assert open(os.path.join(out, f), "rb").read() == open(os.path.join(ddir, f), "rb").read()
    base, tuned = load_reconstructor(ddir)[0], load_reconstructor(out)[0]
    assert tuned.config == base.config  # fine-tuning keeps the shape
    moved = max(float((a - b).abs().max()) for a, b in zip(tuned.state_dict().values(), base.state_dict().values()))
    assert moved > 0  # and trains it
    stamp = os.path.getmtime(os.path.join(out, "mae.safetensors"))
    assert with_reconstructor(policy, data, ddir, out, init=ddir) == out  # made once, then reused
    assert os.path.getmtime(os.path.join(out, "mae.safetensors")) == stamp
