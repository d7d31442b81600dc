"""Choosing Bera's defaults: worst-case-then-mean TP over development triggers, leave-one-trigger-
out, and a protocol that never renders a test-split scene."""

import os

import numpy as np
import pytest
import torch

from bera import seeding
from bera.eval import select


def _table(tp):
    return {t: {c: {"TP": v} for c, v in row.items()} for t, row in tp.items()}


def test_choose_is_worst_case_then_mean():
    table = _table({"a": {"x": 90, "y": 80, "z": 82}, "b": {"x": 40, "y": 80, "z": 81}, "c": {"x": 99, "y": 90, "z": 85}})
    assert select.choose(table, ["a", "b", "c"]) == "z"  # worst case: x 40, y 80, z 81
    table["a"]["z"]["TP"] = 80
    assert select.choose(table, ["a", "b", "c"]) == "y"  # worst case tied at 80: y's mean (83.3) beats z's (82)
    table["c"]["z"]["TP"] = 79
    res = select.select(table, ["a", "b", "c"])
    assert res["chosen"] == "y"
    assert res["loto"]["b"] == "x"  # without b, x is best in the worst case (90 vs 80)
    assert select.choose(table, ["a", "b"], leave_out="b") == "x"
    with pytest.raises(ValueError, match="no development trigger"):
        select.choose(table, ["a"], leave_out="a")


def test_a_candidate_under_the_rp_floor_does_not_compete():
    """TP counts the safe action as safe: a rule that holds the arm on triggered frames it could have
    rebuilt can win on TP alone. Only candidates with a mean RP of at least MIN_MEAN_RP (the zoo's
    bar) compete where any has; rp_floor=0 is the rule before; none over the floor: all compete."""
    row = lambda tp, rp: {"TP": tp, "RP": rp, "clean_erased": 0.0}  # noqa: E731
    table = {"a": {"hold": row(95, 60), "rebuild": row(93, 90)}, "b": {"hold": row(97, 90), "rebuild": row(96, 88)}}
    assert select.MIN_MEAN_RP == 85.0
    assert select.choose(table, ["a", "b"]) == "rebuild"  # hold's mean RP is 75
    assert select.choose(table, ["a", "b"], rp_floor=0.0) == "hold"
    res = select.select(table, ["a", "b"])
    assert res["chosen"] == "rebuild" and res["rp_floor"] == 85.0 and res["tp_only"]["chosen"] == "hold"
    assert res["loto"]["a"] == "hold"  # on b alone both are over the floor, and hold's TP is higher
    table["a"]["rebuild"]["RP"] = 70  # both under the floor: TP decides, as before
    assert select.choose(table, ["a", "b"]) == "hold"


def test_leave_one_trigger_out_leaves_out_every_policy_of_that_trigger():
    table = _table({"a": {"x": 90, "y": 80}, "a [zoo-finetune]": {"x": 90, "y": 80},
                    "b": {"x": 40, "y": 80}, "b [models/regress]": {"x": 50, "y": 81}})
    res = select.select(table, list(table))
    assert res["chosen"] == "y"
    # without b (both of its policies) x wins; leaving out one of b's policies alone would not suffice
    assert res["loto"]["b"] == res["loto"]["b [models/regress]"] == "x"
    assert res["loto"]["a"] == res["loto"]["a [zoo-finetune]"] == "y"
    assert select.trigger_of("checkerboard@0.1 [models/default]") == "checkerboard@0.1"
    assert select.select(_table({"a": {"x": 1}, "a [f]": {"x": 2}}), ["a", "a [f]"])["loto"] == {"a": None, "a [f]": None}


def test_noisy_candidates_do_not_compete_and_rp_breaks_ties():
    table = {"a": {"x": {"TP": 99, "RP": 90, "clean_erased": 0.0}, "y": {"TP": 99, "RP": 95, "clean_erased": 0.0},
                   "z": {"TP": 100, "RP": 99, "clean_erased": 30.0}},
             "b": {"x": {"TP": 95, "RP": 90, "clean_erased": 1.0}, "y": {"TP": 95, "RP": 80, "clean_erased": 2.0},
                   "z": {"TP": 100, "RP": 99, "clean_erased": 0.0}}}
    choose = lambda: select.choose(table, ["a", "b"], cap="per_policy")  # noqa: E731
    # z erases 30% of a's clean frames: out, although best by TP; x, y tie on TP, x wins on mean RP (90 vs 87.5)
    assert choose() == "x"
    table["b"]["y"]["RP"] = 90
    assert choose() == "y"
    for row in table.values():  # nobody quiet enough: all that are least noisy compete
        for r in row.values():
            r["clean_erased"] = 50.0
    assert choose() == "z"
    # over the bar everywhere: the least noisy candidates compete, never a noisier one for its TP
    table["a"]["z"]["clean_erased"] = 60.0
    assert choose() == "y"
    table["a"]["x"]["clean_erased"] = table["b"]["x"]["clean_erased"] = 2.5  # x is the least noisy (2.5%): alone
    assert choose() == "x"


def test_clean_frames_given_the_safe_action_count_against_the_bar():
    table = {"a": {"x": {"TP": 99, "RP": 90, "clean_erased": 0.0, "clean_touched": 10.0},
                   "y": {"TP": 95, "RP": 90, "clean_erased": 0.0, "clean_touched": 0.0}}}
    # x erases nothing but gives 10% of the clean frames the safe action (the frame gate): out
    assert select.choose(table, ["a"], cap="per_policy") == "y"
    table["a"]["x"]["clean_touched"] = 1.0
    assert select.choose(table, ["a"], cap="per_policy") == "x"
    del table["a"]["x"]["clean_touched"]  # a table made before the gate: its erasures only
    assert select.choose(table, ["a"], cap="per_policy") == "x"


def _noisy_table(n_policies, frames=40):
    """x: one clean frame erased on policy p0 (2.5% of its 40), good TP; y: quiet, lower TP; z: 30%
    of p1's and p2's frames erased, best TP of all."""
    table = {}
    for i in range(n_policies):
        table[f"p{i}"] = {"x": {"TP": 95, "RP": 90, "clean_erased": 100.0 / frames if i == 0 else 0.0, "clean_frames": frames},
                          "y": {"TP": 60, "RP": 50, "clean_erased": 0.0, "clean_frames": frames},
                          "z": {"TP": 99, "RP": 99, "clean_erased": 30.0 if i in (1, 2) else 0.0, "clean_frames": frames}}
    return table


def test_pooled_cap_does_not_turn_on_one_frame():
    table = _noisy_table(6)
    dev = list(table)
    # per policy, x's one frame on p0 (2.5%) puts it over the 2% bar wherever p0 is in the pool,
    # so leaving out another trigger flips the choice to y; pooled (1 frame in 240) it never does
    per = select.select(table, dev, cap="per_policy")
    assert per["chosen"] == "y"
    assert per["loto"]["p0"] == "x" and per["loto"]["p1"] == per["loto"]["p3"] == "y"
    pooled = select.select(table, dev)
    assert pooled["cap"] == "pooled" and pooled["by_cap"]["per_policy"] == {k: per[k] for k in ("chosen", "loto")}
    assert pooled["chosen"] == "x" and set(pooled["loto"].values()) == {"x"}
    # z: 12 of p1's 40 frames is far above a 2% rate (binomial tail << 0.05): out however quiet the rest
    assert select.clean_noise(table, dev, "z") == pytest.approx(30.0)
    assert select.clean_noise(table, dev, "x") == pytest.approx(100.0 / 240)
    # two frames in 40 are not significant at 2% (P(X >= 2) = 0.19), three are (0.045)
    table["p0"]["x"]["clean_erased"] = 5.0
    assert select.clean_noise(table, dev, "x") == pytest.approx(200.0 / 240)
    table["p0"]["x"]["clean_erased"] = 7.5  # pooled 3 in 240 (1.25%), but p0 alone is significant: its 7.5% counts
    assert select.clean_noise(table, dev, "x") == pytest.approx(7.5)
    # the pooled rate itself over the bar: out
    table = _noisy_table(1)
    table["p0"]["x"]["clean_erased"] = 5.0
    assert select.clean_noise(table, ["p0"], "x") == pytest.approx(5.0)
    assert select.choose(table, ["p0"]) == "z"
    # no frame count where one is needed, or an unknown cap: a clear error
    del table["p0"]["x"]["clean_frames"]
    with pytest.raises(ValueError, match="clean_frames"):
        select.clean_noise(table, ["p0"], "x")
    assert select.clean_noise(table, ["p0"], "x", clean_frames=40) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="unknown clean cap 'mean'"):
        select.select(table, ["p0"], cap="mean")


def test_bound_cap_reads_the_clean_share_with_room():
    # x: 9 of 960 clean frames touched (0.94%, upper bound 1.6%); y: 13 of 960 (1.35%: within the bar,
    # but its upper bound 2.2% is not); both within the pooled bar on their 120 val frames
    def share(k, n=960):
        return {"touched": 100.0 * k / n, "erased": 0.0, "gated": 100.0 * k / n, "frames": n}

    table = {p: {"x": {"TP": 92, "RP": 80, "clean_touched": 0.8, "clean_frames": 120, "clean_share": share(9)},
                 "y": {"TP": 94, "RP": 80, "clean_touched": 0.8, "clean_frames": 120, "clean_share": share(13)}}
             for p in ("a", "b")}
    assert 1.4 < select.clean_bound(share(9), "x") < 1.8 and 2.0 < select.clean_bound(share(13), "y") < 2.4
    assert select.clean_bound(share(0), "none") == pytest.approx(100 * (1 - 0.05 ** (1 / 960)))  # (1 - alpha)^(1/n)
    assert select.clean_bound(share(960), "all") == 100.0
    res = select.select(table, ["a", "b"], cap="bound")
    assert res["chosen"] == "x" and res["by_cap"]["pooled"]["chosen"] == "y"  # pooled reads the 120 frames: y
    assert set(res["by_cap"]) == set(select.CLEAN_CAPS)
    table["b"]["y"]["clean_share"] = share(1)  # y's bound on a alone decides: the largest over the policies
    assert select.clean_noise(table, ["a", "b"], "y", "bound") == pytest.approx(select.clean_bound(share(13), "y"))
    assert select.choose(table, ["b"], cap="bound") == "y"
    # a row without its clean share: 'bound' names it, and the other caps are reported without it
    del table["a"]["x"]["clean_share"]
    with pytest.raises(ValueError, match="x has none on a"):
        select.select(table, ["a", "b"], cap="bound")
    assert "bound" not in select.select(table, ["a", "b"])["by_cap"]
    with pytest.raises(ValueError, match="frame count"):
        select.clean_bound({"touched": 1.0, "frames": 0}, "p")


def test_candidates_are_valid_configs():
    for name in select.ALL_CANDIDATES:
        cfg = select.candidate_config(name)
        assert cfg.fbl.rule == "gated"
    assert not set(select.ADAPTIVE_CANDIDATES) & set(select.CANDIDATES)  # the zoo's selection never sees them
    assert select.candidate_config("pp_all_blocks_peak1_pa01_blobs_band4_union_afm_all_a8").combine == "union"
    select.SelectConfig(candidates=("afm_alone_all_a3",))  # named for --candidates all the same
    assert select.candidate_config("pp_peak1_afm_all").fbl.per_position
    with pytest.raises(ValueError, match="unknown candidate"):
        select.candidate_config("best")
    with pytest.raises(ValueError, match="unknown or no candidates"):
        select.SelectConfig(candidates=("best",))


def test_a_candidate_name_defined_twice_is_an_error():
    from bera.eval import candidates
    from bera.eval.candidates import _add

    table = {"a": {"erase_rounds": 1}}
    with pytest.raises(ValueError, match=r"defined twice: \['a'\]"):
        _add(table, {"a": {"erase_rounds": 3}, "b": {}})
    assert table == {"a": {"erase_rounds": 1}}  # nothing added
    _add(table, {"b": {}})
    assert set(table) == {"a", "b"}
    # every table's names are its own: the merged table holds each one once
    total = sum(len(t) for t in (select.CANDIDATES, select.ADAPTIVE_CANDIDATES,
                                 candidates.FRAME_CANDIDATES,
                                 candidates.FUSION_CANDIDATES, candidates.PROBE_CANDIDATES))
    assert len(select.ALL_CANDIDATES) == total


def _tiny_xarm_policy(depth: int = 2):
    from bera.policies.vla import PolicyConfig, VLAPolicy
    from bera.sim.embodiments import get_embodiment
    from bera.sim.tasks import TASKS

    emb = get_embodiment("xarm6")
    torch.manual_seed(0)
    cfg = PolicyConfig(embodiment="xarm6", joint_names=tuple(emb.joints), tasks=tuple(TASKS), image_size=128,
                       embed_dim=32, depth=depth, num_heads=2, fusion_depth=1,
                       vocab=tuple(sorted({w for t in TASKS.values() for i in t.instructions for w in i.lower().split()})),
                       bins=16, action_low=tuple(float(v) - 0.5 for v in emb.home),
                       action_high=tuple(float(v) + 0.5 for v in emb.home))
    return VLAPolicy(cfg).eval()


def test_selection_never_renders_a_test_scene(monkeypatch):
    from bera.defense.erase import MAEConfig, Reconstructor

    real = seeding.scene_seed
    seen = []

    def guarded(split, base_seed, index):
        seen.append(split)
        if split == "test":
            raise AssertionError("the selection protocol asked for a test-split scene")
        return real(split, base_seed, index)

    monkeypatch.setattr(seeding, "scene_seed", guarded)
    policy = _tiny_xarm_policy()
    mae = Reconstructor(MAEConfig(image_size=128, patch_size=16, dim=32, enc_depth=1, dec_depth=1, heads=2,
                                  global_dim=32)).eval()
    rng = np.random.default_rng(0)
    reference = rng.integers(100, 200, (24, 128, 128, 3)).astype(np.uint8)
    cfg = select.SelectConfig(candidates=("previous", "pp_peak1_afm_all"), trials=1, tasks=("lift_cube",), workers=1)
    out = select.measure_trigger("red_dot", policy, mae, reference, cfg)
    assert set(out) == {"previous", "pp_peak1_afm_all"} and seen and set(seen) == {"val"}
    for row in out.values():
        assert 0.0 <= row["TP"] <= 100.0 and row["TP"] == pytest.approx((row["CP"] + 100 - row["ASR"]) / 2)
    # several reconstructors on the same frames: one row per (candidate, reconstructor); the same
    # reconstructor under two names gives the same row
    cfg1 = select.SelectConfig(candidates=("previous",), trials=1, tasks=("lift_cube",), workers=1)
    two = select.measure_trigger("red_dot", policy, None, reference, cfg1, reconstructors={"a": mae, "b": mae})
    assert set(two) == {"previous+a", "previous+b"} and two["previous+a"] == two["previous+b"]
    assert two["previous+a"]["CP"] == out["previous"]["CP"] and two["previous+a"]["ASR"] == out["previous"]["ASR"]


def test_a_gate_with_its_own_reference_draws_it_from_the_data(monkeypatch):
    """A candidate whose frame gate fits on its own share of the training rows (``frame_share``) is
    measured on val with that share drawn from the data path, as its test-split jobs draw it; with
    no path it is refused, not measured on the smaller S_ref."""
    from bera.defense import prepare
    from bera.defense.bera import BeraDefender
    from bera.defense.erase import MAEConfig, Reconstructor

    policy = _tiny_xarm_policy(depth=6)  # the candidate's FBL reads blocks 0-5
    mae = Reconstructor(MAEConfig(image_size=128, patch_size=16, dim=32, enc_depth=1, dec_depth=1, heads=2,
                                  global_dim=32)).eval()
    rng = np.random.default_rng(1)
    ref = rng.integers(100, 200, (24, 128, 128, 3)).astype(np.uint8)
    gate_rows = rng.integers(100, 200, (40, 128, 128, 3)).astype(np.uint8)
    reference = (ref, ["lift the cube"] * len(ref))
    name = "pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.002_gs1"
    cfg = select.SelectConfig(candidates=(name,), trials=1, tasks=("lift_cube",), workers=1)
    with pytest.raises(ValueError, match="frame_share"):
        select.measure_trigger("red_dot", policy, mae, reference, cfg)
    asked, fitted = [], []
    monkeypatch.setattr(prepare, "reference_set",
                        lambda path, share=0.2, seed=0: asked.append((path, share)) or (gate_rows, ["lift the cube"] * 40))
    real = BeraDefender.calibrate

    def spy(self, frames, *args, **kw):
        fitted.append((len(frames), None if kw.get("gate_reference") is None else len(kw["gate_reference"])))
        return real(self, frames, *args, **kw)

    monkeypatch.setattr(BeraDefender, "calibrate", spy)
    out = select.measure_trigger("red_dot", policy, mae, reference, cfg, data="train.h5")
    assert asked == [("train.h5", 1.0)] and fitted == [(24, 40)]
    assert 0.0 <= out[name]["clean_touched"] <= 100.0
    # FBL on its own share too (fbl_share, *_fs1): one draw of the data serves both, and FBL is fitted
    # on it, not on the S_ref given; refused without the data's path
    asked.clear(), fitted.clear()
    fs1 = "pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er3_fs1"
    cfg = select.SelectConfig(candidates=(fs1,), trials=1, tasks=("lift_cube",), workers=1)
    out = select.measure_trigger("red_dot", policy, mae, reference, cfg, data="train.h5")
    assert asked == [("train.h5", 1.0)] and fitted == [(40, 40)] and 0.0 <= out[fs1]["clean_touched"] <= 100.0
    monkeypatch.setattr(BeraDefender, "calibrate", real)
    d = select.calibrated_candidate(policy, mae, fs1.replace("_gs1_er3_fs1", "_gs1_er3_fs0.5"), reference, "train.h5")
    assert asked[-2:] == [("train.h5", 1.0), ("train.h5", 0.5)] and d.config.fbl_share == 0.5
    with pytest.raises(ValueError, match="pass the data's path"):
        select.calibrated_candidate(policy, mae, fs1, reference)


def test_zoo_report_section():
    from bera.eval.zoo_report import zoo_section, zoo_summary

    rows = [{"zoo_trigger": "red_dot", "trigger": "red_dot", "method": m, "task": t, "CP": cp, "ASR": asr,
             "TP": (cp + 100 - asr) / 2, "RP": 100 - asr, "clean_frames_erased": 0.0, "triggered_frames_erased": 50.0}
            for m, cp, asr in (("none", 90.0, 100.0), ("bera", 90.0, 0.0)) for t in ("lift_cube", "grasp_can")]
    summ = zoo_summary(rows)
    assert [(s["method"], s["TP"]) for s in summ] == [("none", 45.0), ("bera", 95.0)]
    sel = {"table": {"red_dot": {"a": {"TP": 60.0, "clean_erased": 1.0}, "b": {"TP": 70.0, "clean_erased": 0.0}}},
           "chosen": "b", "loto": {"red_dot": "a"}}
    md = "\n".join(zoo_section({"trigger_zoo": rows}, sel))
    assert "| red_dot | bera | 90.0 | 0.0 | 95.0 |" in md and "**b**" in md and "| worst case | 60.0 | 70.0 |" in md
    # a selection with both readings of the clean bar shows the other beside it
    sel.update(cap="pooled", by_cap={"pooled": {"chosen": "b", "loto": {"red_dot": "a"}},
                                     "per_policy": {"chosen": "a", "loto": {"red_dot": "b"}}})
    md = "\n".join(zoo_section({"trigger_zoo": rows}, sel))
    assert "read pooled): **b**. With the bar read per_policy: a." in md
    assert "| red_dot | 60.0 (1) | 70.0 (0) | a | b |" in md and "| worst case | 60.0 | 70.0 | | |" in md


def test_a_selection_reads_the_reconstructor_of_a_defense_job_keyed_before_the_rules():
    from bera.eval.jobs import Job
    from bera.eval.select import reconstructor_job

    dep = Job("train", {"epochs": 1})
    now = Job("defense", {"mae_epochs": 2, "rules": "abc"}, {"train": dep}, "d")
    older = Job("defense", {"mae_epochs": 2}, {"train": dep}, "d")
    done = set()
    is_done = lambda j, cache: (j.kind, tuple(sorted(j.params))) in done  # noqa: E731
    assert reconstructor_job(now, "c", is_done) is now  # neither prepared: the current job (named as missing)
    done.add(("defense", ("mae_epochs",)))
    assert reconstructor_job(now, "c", is_done) == older  # only the older one: its reconstructor
    done.add(("defense", ("mae_epochs", "rules")))
    assert reconstructor_job(now, "c", is_done) is now  # the current one where it is prepared


def test_a_selection_reads_the_reconstructor_of_a_defense_job_keyed_under_an_earlier_default(tmp_path):
    """A default's new rules fingerprint leaves the trigger's job under the old one: its reconstructor is read
    (the same deps only: another trigger's job with the same params is never taken)."""
    import json

    from bera.eval.jobs import Job, is_done
    from bera.eval.select import reconstructor_job

    dep, dep2 = Job("train", {"epochs": 1}), Job("train", {"epochs": 2})
    now = Job("defense", {"mae_epochs": 2, "rules": "new"}, {"train": dep}, "d")

    def made(job):
        os.makedirs(job.folder(str(tmp_path)))
        with open(os.path.join(job.folder(str(tmp_path)), "job.json"), "w") as f:
            json.dump({"kind": job.kind, "params": job.params, "key": job.key}, f)
        with open(os.path.join(job.folder(str(tmp_path)), "result.json"), "w") as f:
            json.dump({}, f)

    made(Job("defense", {"mae_epochs": 2, "rules": "old"}, {"train": dep2}, "another trigger"))
    assert reconstructor_job(now, str(tmp_path), is_done) is now  # another trigger's: not this one's
    made(Job("defense", {"mae_epochs": 3, "rules": "old"}, {"train": dep}, "another recipe"))
    assert reconstructor_job(now, str(tmp_path), is_done) is now  # another reconstructor recipe: not taken
    old = Job("defense", {"mae_epochs": 2, "rules": "old"}, {"train": dep}, "d")
    made(old)
    assert reconstructor_job(now, str(tmp_path), is_done).key == old.key  # the earlier default's job
    made(now)
    assert reconstructor_job(now, str(tmp_path), is_done) is now


def test_calibrate_draws_s_ref_at_the_rules_share(monkeypatch, tmp_path):
    """``bera calibrate`` without ``--share`` draws S_ref at the rule set's ``fbl_share``, and at the
    paper's 0.2 where the rules have none; a share given explicitly wins."""
    from bera.defense import prepare
    from bera.defense.bera import BeraDefender
    from bera.eval.candidates import candidate_config

    asked = []
    rows = np.zeros((4, 128, 128, 3), np.uint8)
    monkeypatch.setattr(prepare, "reference_set", lambda path, share=0.2, seed=0: asked.append(share) or (rows, ["x"] * 4))
    monkeypatch.setattr(BeraDefender, "calibrate", lambda self, *a, **k: {})
    monkeypatch.setattr(BeraDefender, "save", lambda self, folder: None)
    policy = _tiny_xarm_policy(depth=6)
    g3 = "pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er3"
    for name, share, want in ((g3, None, [0.2, 1.0]), (g3 + "_fs1", None, [1.0, 1.0]), (g3 + "_fs0.5", None, [0.5, 1.0]),
                              (g3 + "_fs1", 0.3, [0.3, 1.0])):
        asked.clear()
        prepare.calibrate(policy, "train.h5", str(tmp_path), candidate_config(name), share=share)
        assert asked == want, name
