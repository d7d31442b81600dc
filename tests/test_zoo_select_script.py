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
