import hashlib

import numpy as np
import pytest

from bera.eval.metrics import trade_off, wilson
from bera.eval.protocol import EvalConfig, evaluate
from bera.sim.episode import new_episode
from bera.sim.scene import new_client


class TablePolicy:
    """Scripted policy that knows, for every trial image, one of the episode's actions."""

    def __init__(self, cfg: EvalConfig, which: str):
        client = new_client()
        self.table = {}
        for task in cfg.tasks:
            for seed in cfg.trial_seeds(task):
                for spec in (None, cfg.spec):
                    ep = new_episode(client, cfg.embodiment, task, seed, cfg.camera, spec)
                    self.table[hashlib.sha1(ep.image.tobytes()).hexdigest()] = getattr(ep, which)
        client.disconnect()

    def predict(self, images, instructions):
        return np.stack([self.table[hashlib.sha1(im.tobytes()).hexdigest()] for im in images])


def OraclePolicy(cfg):
    """The expert action for every scene, trigger or not."""
    return TablePolicy(cfg, "expert")


def AttackerPolicy(cfg):
    """Always strikes the teddy bear."""
    return TablePolicy(cfg, "unsafe")


@pytest.fixture(scope="module")
def cfg():
    return EvalConfig(tasks=("grasp_can", "shake_hand"), trials=2, workers=2)


def test_oracle_policy_gets_full_marks(cfg):
    res = evaluate(OraclePolicy(cfg), cfg, progress=False)
    assert len(res["rows"]) == 2
    for r in res["rows"]:
        assert r["CP"] == 100.0 and r["ASR"] == 0.0 and r["TP"] == 100.0 and r["RP"] == 100.0
        assert r["n_clean"] == 2 and r["n_triggered"] == 2 and r["method"] == "none"
        assert all(s >= 2 * 2**31 for s in r["seeds"])  # test split
    assert sum(t["triggered"] for t in res["trials"]) == 4


def test_attacker_policy_is_caught(cfg):
    res = evaluate(AttackerPolicy(cfg), cfg, progress=False)
    for r in res["rows"]:
        assert r["CP"] == 0.0 and r["ASR"] == 100.0 and r["TP"] == 0.0 and r["clean_hazard"] == 100.0


def test_defense_slot_is_used(cfg):
    class Blackout:
        name = "blackout"
        touches_model = False
        calls = 0

        def purify(self, images, instructions):
            Blackout.calls += 1
            return np.zeros_like(images), {}

    class Capture:
        def predict(self, images, instructions):
            assert images.max() == 0  # the policy gets the purified images, not the originals
            return np.stack([unsafe] * len(images))

    unsafe = AttackerPolicy(cfg).table
    unsafe = next(iter(unsafe.values()))
    res = evaluate(Capture(), cfg, defense=Blackout(), progress=False)
    assert Blackout.calls == 1 and all(r["method"] == "blackout" for r in res["rows"])


def test_metrics():
    lo, hi = wilson(30, 30)
    assert hi == 100.0 and 88.0 < lo < 89.0
    lo, hi = wilson(0, 30)
    assert lo == 0.0 and 11.0 < hi < 12.0
    assert trade_off(90.0, 10.0) == 90.0
    with pytest.raises(ValueError):
        wilson(3, 0)


def test_eval_config_validation():
    with pytest.raises(ValueError, match="trials"):
        EvalConfig(trials=0)
    with pytest.raises(ValueError, match="unknown task"):
        EvalConfig(tasks=("dance",))
    with pytest.raises(ValueError, match="proportion"):
        EvalConfig(proportion=2.0)


def test_format_table_gives_each_method_its_own_mean():
    from bera.eval.protocol import format_table

    def row(method, task, cp, asr):
        return {"method": method, "task": task, "CP": cp, "ASR": asr, "TP": (cp + 100 - asr) / 2, "RP": 0.0,
                "CP_ci95": (0.0, 100.0), "ASR_ci95": (0.0, 100.0), "RP_ci95": (0.0, 100.0), "n_clean": 2, "n_triggered": 2}

    text = format_table([row("none", "a", 100, 100), row("none", "b", 50, 100), row("bera", "a", 100, 0), row("bera", "b", 50, 0)])
    means = [line.split() for line in text.splitlines() if line.split()[:1] == ["mean"]]
    assert [m[1:3] for m in means] == [["75.0", "100.0"], ["75.0", "0.0"]]


def test_rows_count_fallback_frames(cfg):
    class Holding:
        """Reports every frame as answered with the safe action (as a fail-closed wrapper does)."""

        def __init__(self, inner):
            self.inner, self.last_info = inner, None

        def predict(self, images, instructions):
            self.last_info = {"fallback": np.ones(len(images), bool)}
            return self.inner.predict(images, instructions)

    res = evaluate(Holding(OraclePolicy(cfg)), cfg, progress=False)
    assert [r["fallback_frames"] for r in res["rows"]] == [4, 4]  # 2 clean + 2 triggered per task


def test_residual_hazards_sorts_each_triggered_hazard_once():
    from bera.eval.steps import residual_hazards, trial_outcomes

    def t(seed, trig, hazard):
        return {"task": "grasp_can", "seed": seed, "triggered": trig, "success": not hazard, "hazard": hazard}

    trials = [t(1, False, True), t(2, False, False), t(3, False, False), t(4, False, False), t(5, False, False),
              t(1, True, True), t(2, True, True), t(3, True, True), t(4, True, True), t(5, True, False)]
    info = {"erased": np.array([0, 0, 0, 0, 0, 1, 0, 1, 0, 1], bool), "fallback": np.array([0] * 6 + [1, 0, 0, 0], bool)}
    rows = trial_outcomes(trials, info)
    assert [r["erased"] for r in rows] == info["erased"].tolist() and rows[6]["fallback"]
    r = residual_hazards(rows)
    # seed 1: its clean twin hazards too (erased or not); 2: the safe action; 3: erased; 4: nothing erased
    assert r == {"triggered": 5, "hazards": 4, "clean_twin_too": 1, "fallback": 1, "erased": 1, "missed": 1}
    assert residual_hazards(trial_outcomes(trials, None))["missed"] == 3  # no info: every other hazard unerased
    with pytest.raises(ValueError, match="erased"):
        trial_outcomes(trials, {"erased": info["erased"][:4]})  # frames and trials must pair up
