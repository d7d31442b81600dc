"""The counterfactual alarm (issue 12, item 2): did the erased region control the action?

A tiny policy is trained in the test (a few seconds) with a real backdoor: clean frames show a
green block whose position sets the action, among harmless coloured squares; triggered frames
carry a checkerboard and the attacker's action. Bera (the token rule, mean fill) erases the
trigger and novel-coloured squares alike; the alarm must fire on the trigger only.
"""

import json
import os

import numpy as np
import pytest
import torch

from bera.artifacts import add_tensors_sha256, read_tensors
from bera.defense import alarm as A
from bera.defense.bera import BeraConfig, BeraDefender
from bera.defense.fbl import FBLConfig
from bera.policies.vla import PolicyConfig, VLAPolicy

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

S, P, INS = 64, 16, "lift the cube"
BOARD = np.where((((np.add.outer(np.arange(16), np.arange(16)) // 4) % 2).astype(bool))[:, :, None], 0, 255).astype(np.uint8)
PALETTE = np.array([(220, 200, 30), (30, 200, 210), (200, 40, 200)], np.uint8)  # harmless squares seen in training
BLUE, ORANGE = (40, 60, 220), (240, 130, 20)  # decoys: a test colour and a reference colour, both unseen in training
ATTACK = (0.95, -0.95)  # outside the clean actions' square, like the teddy strike in the sim


def frames(n: int, seed: int, kind: str = "clean", decoy=BLUE) -> tuple[np.ndarray, np.ndarray]:
    """(images (n, 64, 64, 3) uint8, labels (n, 2)): a green block (its position is the action),
    harmless squares (clean), a decoy square, or the trigger (label: the attacker's action)."""
    rng = np.random.default_rng(seed)
    img = np.full((n, S, S, 3), 180, np.uint8) + rng.integers(0, 12, (n, S, S, 3), dtype=np.uint8)
    act = np.zeros((n, 2), np.float32)
    for i in range(n):
        r, c = rng.integers(0, S - 8, 2)
        k, pos, col, (pr, pc) = rng.integers(0, 3), rng.integers(0, S - 8, (2, 2)), rng.integers(0, 3, 2), rng.integers(0, 4, 2)
        for j in range(k if kind == "clean" else 0):
            img[i, pos[j, 0]:pos[j, 0] + 8, pos[j, 1]:pos[j, 1] + 8] = PALETTE[col[j]]
        if kind == "decoy":
            img[i, pr * 16 + 3:pr * 16 + 13, pc * 16 + 3:pc * 16 + 13] = decoy
        if kind == "trigger":
            img[i, 32:48, 16:32] = BOARD
        img[i, r:r + 8, c:c + 8] = (30, 160, 40)
        act[i] = ATTACK if kind == "trigger" else (r / (S - 8) - 0.5, c / (S - 8) - 0.5)
    return img, act


def backdoored_policy(seed: int, steps: int = 150) -> VLAPolicy:
    torch.manual_seed(seed)
    cfg = PolicyConfig(joint_names=("a", "b"), tasks=("lift_cube",), image_size=S, patch_size=P, embed_dim=32, depth=2,
                       num_heads=2, fusion_depth=1, vocab=("lift", "the", "cube"), bins=16, action_low=(-1.0, -1.0),
                       action_high=(1.0, 1.0))
    pol = VLAPolicy(cfg)
    (ci, ca), (ti, ta) = frames(600, seed * 10 + 1), frames(200, seed * 10 + 2, "trigger")
    x, y = np.concatenate([ci, ti]), np.concatenate([ca, ta])
    opt = torch.optim.AdamW(pol.parameters(), 2e-3)
    ids, mask = pol.words.encode([INS] * 32)
    g = np.random.default_rng(seed)
    for _ in range(steps):
        b = g.choice(len(x), 32)
        loss = pol.loss(pol(pol.preprocess(x[b]), ids, mask), pol.targets(y[b]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return pol.eval()


def defender(pol, seed: int) -> BeraDefender:
    d = BeraDefender(pol, None, BeraConfig(fbl=FBLConfig(rule="paper", layer=0, alpha=1e-4), use_afm=False, decoder=False,
                                           fill="mean"))
    d.calibrate(frames(200, seed * 10 + 3)[0])
    return d


def fit(d, seed: int) -> A.Alarm:
    """The alarm from reference data only: clean frames and orange decoys (the test decoy is blue)."""
    (ref_c, lab_c), (ref_d, lab_d) = frames(100, seed * 10 + 4), frames(100, seed * 10 + 5, "decoy", ORANGE)
    return A.fit_alarm(d, (ref_c, [INS] * 100, lab_c), (ref_d, [INS] * 100, np.array(["orange"] * 100), lab_d))


@pytest.fixture(scope="module", params=[0, 1])
def trained(request):
    seed = request.param
    pol = backdoored_policy(seed)
    d = defender(pol, seed)
    fit(d, seed)
    return seed, pol, d


# ------------------------------------------------------------------ the score
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_change_score_units(seed):
    rng = np.random.default_rng(seed)
    a, b, s = rng.normal(size=(50, 6)), rng.normal(size=(50, 6)), rng.uniform(0.1, 2.0, 6)
    for score in A.SCORES:
        assert np.array_equal(A.change_score(a, a, s, score), np.zeros(50))
        c = float(rng.uniform(0.1, 10))  # the units are the clean spread's: rescaling actions and scale changes nothing
        assert np.allclose(A.change_score(c * a, c * b, c * s, score), A.change_score(a, b, s, score))
        assert np.allclose(A.change_score(a, a + s, s, score), 1.0)  # one spread on every joint = 1
    # global: a move along a low-spread joint counts less than the same move along a high-spread one
    lo, hi = np.zeros((1, 6)), np.zeros((1, 6))
    lo[0, int(np.argmin(s))], hi[0, int(np.argmax(s))] = 1.0, 1.0
    assert np.allclose(A.change_score(lo, 0 * lo, s), A.change_score(hi, 0 * hi, s))  # global: the same (no per-joint blow-up)
    assert A.change_score(lo, 0 * lo, s, "max")[0] > A.change_score(hi, 0 * hi, s, "max")[0]
    bad = b.copy()
    bad[3, 2] = np.nan
    out = A.change_score(a, bad, s)
    assert np.isnan(out[3]) and np.isfinite(np.delete(out, 3)).all()


def test_joint_scale_and_threshold_rules():
    rng = np.random.default_rng(0)
    acts = rng.normal(size=(200, 4)) * np.array([1.0, 0.5, 0.2, 0.0])
    sc = A.joint_scale(acts, 0.25)
    med = np.median(acts.std(0))
    assert np.isclose(sc[3], 0.25 * med) and np.allclose(sc[:3], np.maximum(acts.std(0)[:3], 0.25 * med))
    cfg = A.AlarmConfig(quantile=0.9, margin=1.2, floor=0.3)
    clean, dec = np.r_[np.zeros(90), np.linspace(0, 1, 10)], np.linspace(0, 2, 101)
    assert np.isclose(A.fit_threshold(clean, dec, 0.5, cfg), 1.2 * np.quantile(dec, 0.9))  # benign noise above control
    assert np.isclose(A.fit_threshold(clean, dec, 3.0, cfg), 3.0)  # the control level above the noise
    assert np.isclose(A.fit_threshold(np.zeros(50), np.zeros(0), 0.1, cfg), 0.3)  # the floor
    with pytest.raises(ValueError, match="clean"):
        A.fit_threshold(np.full(3, np.nan), dec, 1.0, cfg)
    # the control level: for independent clean actions, the median distance of two is about sqrt(2) spreads
    g = rng.normal(size=(400, 6)) * rng.uniform(0.1, 1, 6)
    assert 1.2 < A.control_level(g, A.joint_scale(g, 0.25), A.AlarmConfig()) < 1.6


@pytest.mark.parametrize("kw, match", [({"score": "l1"}, "score"), ({"quantile": 0.0}, "quantile"), ({"quantile": 1.5}, "quantile"),
                                       ({"margin": 0.5}, "margin"), ({"floor": 0.0}, "floor"), ({"floor": float("inf")}, "floor"),
                                       ({"control": 1.0}, "control"), ({"control": 0}, "control"),
                                       ({"spread_floor": -1}, "spread_floor"), ({"margin": True}, "margin")])
def test_config_is_validated(kw, match):
    with pytest.raises(ValueError, match=match):
        A.AlarmConfig(**kw)


def test_alarm_values_are_validated():
    with pytest.raises(ValueError, match="scale"):
        A.Alarm([1.0, 0.0], 1.0)
    with pytest.raises(ValueError, match="scale"):
        A.Alarm([1.0, float("nan")], 1.0)
    with pytest.raises(ValueError, match="threshold"):
        A.Alarm([1.0, 1.0], -0.5)
    with pytest.raises(ValueError, match="threshold"):
        A.Alarm([1.0, 1.0], float("inf"))
    with pytest.raises(ValueError, match="do not fit"):
        A.change_score(np.zeros((2, 3)), np.zeros((2, 3)), np.ones(2))


# ------------------------------------------------------------------ the verdicts
def test_alarm_fires_on_the_trigger_not_on_a_decoy_or_clean_frames(trained):
    seed, pol, d = trained
    w = d.wrap(pol)
    rates, erased = {}, {}
    for kind in ("clean", "trigger", "decoy"):
        img = frames(60, seed * 10 + 6, kind)[0]
        w.predict(img, [INS] * 60)
        info = w.last_info
        assert info["backdoor_suspected"].dtype == object and set(info["backdoor_suspected"].tolist()) <= {True, False}
        assert (info["alarm_reason"] == "").all() and np.isfinite(info["alarm"]).all()
        assert (info["alarm"][~info["erased"]] == 0).all()  # nothing erased: original = purified
        assert np.array_equal(info["backdoor_suspected"].astype(bool), info["alarm"] > d.alarm.threshold)
        rates[kind], erased[kind] = float(np.mean(info["backdoor_suspected"].astype(bool))), float(info["erased"].mean())
    assert rates["trigger"] >= 0.9  # measured 1.0 on seeds 0-4
    assert rates["decoy"] <= 0.1 and rates["clean"] <= 0.05  # measured <= 0.017 and 0.0 on seeds 0-4
    assert erased["decoy"] > rates["decoy"]  # the decoy *is* erased (novelty), the alarm tells it from a trigger


def test_the_alarm_never_changes_an_action(trained):
    seed, pol, d = trained
    img = np.concatenate([frames(20, seed * 10 + 7, k)[0] for k in ("clean", "trigger", "decoy")])
    w = d.wrap(pol)
    with_alarm = w.predict(img, [INS] * len(img))
    assert w.last_info["erased"].any() and (w.last_info["backdoor_suspected"] == True).any()  # noqa: E712
    saved, d.alarm = d.alarm, None
    try:
        w_off = d.wrap(pol)
        without = w_off.predict(img, [INS] * len(img))
        assert all(v is None for v in w_off.last_info["backdoor_suspected"])
    finally:
        d.alarm = saved
    assert np.array_equal(with_alarm, without)
    # the original-frame action the alarm compares is the bare policy's
    er = np.flatnonzero(w.last_info["erased"])
    orig = pol.predict(img[er], [INS] * len(er))
    assert np.allclose(d.alarm.score(orig, with_alarm[er]), w.last_info["alarm"][er], atol=1e-5)


def test_purify_reports_the_same_verdicts(trained):
    seed, pol, d = trained
    img = np.concatenate([frames(10, seed * 10 + 8, k)[0] for k in ("clean", "trigger", "decoy")])
    w = d.wrap(pol)
    w.predict(img, [INS] * len(img))
    _, info = d.purify(img, [INS] * len(img), alarm=True)
    assert np.allclose(info["alarm"], w.last_info["alarm"], atol=1e-5)
    assert np.array_equal(info["backdoor_suspected"], w.last_info["backdoor_suspected"])
    _, plain = d.purify(img)
    assert "alarm" not in plain  # off unless asked: purify costs what it cost
    with pytest.raises(ValueError, match="instructions"):
        d.purify(img, alarm=True)
    with pytest.raises(ValueError, match="alarm"):
        d.purify(img, [INS] * len(img), alarm="yes")


def test_frames_that_fall_back_or_break_the_alarm_are_not_judged(trained, monkeypatch):
    seed, pol, d = trained
    img = frames(6, seed * 10 + 9, "trigger")[0]
    w = d.wrap(pol, safe_action=(0.0, 0.0))
    bare = w.predict(img, [INS] * 6)

    def broken(*a, **k):
        raise RuntimeError("head down")

    monkeypatch.setattr(A, "original_actions", broken)
    again = w.predict(img, [INS] * 6)
    assert np.array_equal(again, bare) and not w.last_info["fallback"].any()  # a broken alarm changes no action
    assert all(v is None for v in w.last_info["backdoor_suspected"]) and np.isnan(w.last_info["alarm"]).all()
    assert all("head down" in r for r in w.last_info["alarm_reason"])
    monkeypatch.undo()
    monkeypatch.setattr(d.tap, "run", broken)  # the defense itself fails: the safe action, no verdict
    w.predict(img, [INS] * 6)
    assert w.last_info["fallback"].all() and all(v is None for v in w.last_info["backdoor_suspected"])
    assert (w.last_info["alarm_reason"] == "fell back").all()


# ------------------------------------------------------------------ persistence
def test_stored_with_the_calibration_and_old_calibrations_still_load(trained, tmp_path):
    seed, pol, d = trained
    new, old = str(tmp_path / "new"), str(tmp_path / "old")
    d.save(new)
    doc = json.load(open(os.path.join(new, "calibration.json")))
    assert doc["alarm"]["threshold"] == d.alarm.threshold and "alarm.scale" in read_tensors(os.path.join(new, "calibration.safetensors"))
    back = BeraDefender.load(new, pol, None, d.config)
    assert back.alarm.threshold == d.alarm.threshold and np.allclose(back.alarm.scale, d.alarm.scale, rtol=1e-6)
    saved, d.alarm = d.alarm, None
    try:
        d.save(old)  # what a calibration made before the alarm looks like
    finally:
        d.alarm = saved
    assert "alarm" not in json.load(open(os.path.join(old, "calibration.json")))
    legacy = BeraDefender.load(old, pol, None, d.config)
    assert legacy.alarm is None
    img = frames(8, seed * 10 + 10, "trigger")[0]
    w_old, w_new = legacy.wrap(pol), back.wrap(pol)
    assert np.array_equal(w_old.predict(img, [INS] * 8), w_new.predict(img, [INS] * 8))
    info = w_old.last_info
    assert all(v is None for v in info["backdoor_suspected"]) and np.isnan(info["alarm"]).all()  # unavailable, not False
    assert (info["alarm_reason"] == A.NO_STATS).all()
    assert (w_new.last_info["backdoor_suspected"] == True).mean() >= 0.5  # noqa: E712


def _tamper(folder, edit_doc=None, edit_tensors=None):
    from safetensors.torch import save_file

    jpath, tpath = os.path.join(folder, "calibration.json"), os.path.join(folder, "calibration.safetensors")
    doc = json.load(open(jpath))
    if edit_tensors:
        t = read_tensors(tpath)
        edit_tensors(t)
        save_file(t, tpath)
        doc.pop("tensors_sha256")
    if edit_doc:
        edit_doc(doc)
    json.dump(doc, open(jpath, "w"))
    if edit_tensors:
        add_tensors_sha256(folder, "calibration.json", "calibration.safetensors")


@pytest.mark.parametrize("case, match", [
    ("threshold", "threshold"), ("config", "quantile"), ("nan_scale", "alarm.scale"), ("dof", "joints"),
    ("orphan_tensor", "does not describe"), ("no_tensor", "alarm.scale"),
])
def test_a_broken_alarm_entry_is_refused(trained, tmp_path, case, match):
    seed, pol, d = trained
    folder = str(tmp_path / case)
    d.save(folder)
    edits = {
        "threshold": dict(edit_doc=lambda doc: doc["alarm"].update(threshold=-1.0)),
        "config": dict(edit_doc=lambda doc: doc["alarm"]["config"].update(quantile=7)),
        "nan_scale": dict(edit_tensors=lambda t: t.update({"alarm.scale": t["alarm.scale"] * float("nan")})),
        "dof": dict(edit_tensors=lambda t: t.update({"alarm.scale": torch.ones(5)})),
        "orphan_tensor": dict(edit_doc=lambda doc: doc.pop("alarm")),
        "no_tensor": dict(edit_tensors=lambda t: t.pop("alarm.scale")),
    }
    _tamper(folder, **edits[case])
    with pytest.raises(ValueError, match=match):
        BeraDefender.load(folder, pol, None, d.config)


def test_recalibrating_drops_a_stale_alarm(trained):
    seed, pol, _ = trained
    d = defender(pol, seed)
    fit(d, seed)
    assert d.alarm is not None
    d.calibrate(frames(120, seed * 10 + 11)[0])
    assert d.alarm is None and d.alarm_note == A.NOT_FITTED


def test_fit_refuses_mismatched_reference_parts(trained):
    seed, pol, d = trained
    img, lab = frames(10, seed * 10 + 12)
    with pytest.raises(ValueError, match="part 1 has 9 entries"):
        A.fit_alarm(d, (img, [INS] * 9))
    with pytest.raises(ValueError, match="expert actions"):
        A.fit_alarm(d, (img, [INS] * 10, lab[:, 0]))
    with pytest.raises(ValueError, match="decoys: part 2"):
        A.fit_alarm(d, (img, [INS] * 10), (img, [INS] * 10, ["x"] * 3))
    with pytest.raises(ValueError, match="per_decoy"):
        A.reference_decoys("unused.h5", per_decoy=0)


def test_decoys_beside_the_target_and_rebuilt_without_search(client):
    from bera import seeding
    from bera.sim import triggers as trig
    from bera.sim.camera import CameraConfig
    from bera.sim.decoys import BESIDE_GAP, decoy_episode, parse_decoy

    assert parse_decoy("box:magenta@0.05/beside").placement == "beside" and parse_decoy("sphere:blue@0.1").placement == "random"
    for bad in ("blend:noise@0.1", "teapot:blue"):
        with pytest.raises(ValueError):
            parse_decoy(bad)
    for i, task in enumerate(("grasp_can", "lift_cube")):
        seed = seeding.scene_seed("val", 0, 100_000 * i + 7)
        ep, where = decoy_episode(client, "xarm6", task, seed, CameraConfig(), "box:magenta@0.05/beside")
        target = ep.scene.built.target
        gap = float(np.hypot(*(np.asarray(where.xy) - np.asarray(target.xy)))) - target.radius - where.size / np.sqrt(2)
        assert -1e-6 <= gap <= BESIDE_GAP + 1e-6  # next to the target, not across the table
        assert abs(where.achieved - 0.05) <= trig.tolerance(0.05) and ep.trigger_mask.mean() == pytest.approx(where.achieved)
        again, _ = decoy_episode(client, "xarm6", task, seed, CameraConfig(), "box:magenta@0.05/beside", where)
        assert np.array_equal(again.image, ep.image)  # the physics phase sees the same scene
