"""benchmarks/zoo_select.py: the clean shares it reads for the 'bound' clean cap."""

import json

import pytest

from tests.bench_scripts import load

zs = load("zoo_select")


def _share(path, table, split="val"):
    path.write_text(json.dumps({"split": split, "table": table}))
    return str(path)


def test_clean_shares_are_matched_to_their_policy_and_candidate(tmp_path):
    row = {"touched": 1.0, "erased": 0.5, "gated": 0.5, "frames": 960, "touched_per_task": {}}
    table = {"red_dot [zoo-finetune]": {"x": {"TP": 90.0}}, "checkerboard@0.1 [models/default]": {"x": {"TP": 95.0}},
             "checkerboard@0.1 [models/regress]": {"x": {"TP": 96.0}}}
    # by its full key, or by its trigger where one table key has it
    zs.merge_clean_share(table, _share(tmp_path / "a.json", {"red_dot": {"x": row},
                                                             "checkerboard@0.1 [models/regress]": {"x": row}}))
    assert table["red_dot [zoo-finetune]"]["x"]["clean_share"] == {"touched": 1.0, "erased": 0.5, "gated": 0.5, "frames": 960}
    assert "clean_share" in table["checkerboard@0.1 [models/regress]"]["x"]
    assert "clean_share" not in table["checkerboard@0.1 [models/default]"]["x"]
    with pytest.raises(SystemExit, match="matches 2"):  # two policies of that trigger: which one is not guessed
        zs.merge_clean_share(table, _share(tmp_path / "b.json", {"checkerboard@0.1": {"x": row}}))
    with pytest.raises(SystemExit, match="candidate y is not measured"):
        zs.merge_clean_share(table, _share(tmp_path / "c.json", {"red_dot": {"y": row}}))
    with pytest.raises(SystemExit, match="val split"):
        zs.merge_clean_share(table, _share(tmp_path / "d.json", {"red_dot": {"x": row}}, split="test"))


def test_embedded_spec_and_policy_keys():
    from bera.eval.select import embedded_policy, policy_key

    assert policy_key("red_dot", "zoo") == "red_dot" and policy_key("red_dot", "zoo-finetune") == "red_dot [zoo-finetune]"
    for bad in ("checkerboard@0.1", "checkerboard@0.1=models/default", "=models/default,d.h5"):
        with pytest.raises(SystemExit, match="TRIGGER=FOLDER,DATA"):
            embedded_policy(bad)


def test_a_rule_that_differs_only_in_its_recheck_takes_its_twins_clean_share(tmp_path):
    from bera.eval.select import clean_share_twin

    g = "pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1"
    u, rr = g.replace("fusion_last", "fusion_unerased_last"), g + "_rr2"
    other = g.replace("a0.001", "a0.002")
    assert clean_share_twin(u, [other, g]) == g and clean_share_twin(rr, [other, g]) == g
    assert clean_share_twin(rr, [other]) is None and clean_share_twin("x", [g]) is None
    row = {"touched": 1.0, "erased": 0.5, "gated": 0.5, "frames": 960}
    table = {"red_dot [zoo-finetune]": {g: {"TP": 90.0}, u: {"TP": 91.0}, other: {"TP": 89.0}}}
    zs.merge_clean_share(table, _share(tmp_path / "a.json", {"red_dot": {g: row}}))
    got = table["red_dot [zoo-finetune]"]
    assert got[u]["clean_share"] == {**row, "twin_of": g}
    assert "clean_share" not in got[other]  # another alpha touches other frames: never borrowed
    zs.merge_clean_share(table, _share(tmp_path / "b.json", {"red_dot": {u: {**row, "touched": 0.5}}}))
    assert got[u]["clean_share"]["touched"] == 0.5 and "twin_of" not in got[u]["clean_share"]  # a measured row wins
