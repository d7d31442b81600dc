"""benchmarks/zoo_rows.py --acceptance: issue 10's bars, met or not, from zoo_prepare JSONs."""

import json

from tests.bench_scripts import load

M = "bera-cand:x"


def _mod():
    return load("zoo_rows")


def _res(cp, asr, rp, erased=None, gated=None):
    row = {"task": "lift_cube", "CP": cp, "ASR": asr, "RP": rp}
    if erased is not None:
        row.update(clean_frames_erased=erased, triggered_frames_erased=90.0)
    if gated is not None:
        row.update(clean_frames_gated=gated)
    return {"mean": {"CP": cp, "ASR": asr, "TP": (cp + 100 - asr) / 2, "RP": rp}, "rows": [row]}


def _write(path, triggers):
    path.write_text(json.dumps({"command": "x", "suite": "zoo-finetune", "family": "reference", "triggers": triggers}))
    return str(path)


def _bars(lines):
    return {ln.split(":")[0][2:]: "**met**" in ln for ln in lines if ln.startswith("- ")}


def test_acceptance_reads_each_bar(tmp_path):
    mod = _mod()
    new = _write(tmp_path / "new.json", {"red_bottle_cap": {M: _res(90.0, 4.0, 86.0, 0.0)},
                                         "checkerboard@0.01": {"none": _res(95.0, 95.0, 0.0), M: _res(94.0, 1.0, 92.0, 0.0)},
                                         "blend:noise@0.15": {"none": _res(97.0, 100.0, 0.0), M: _res(97.0, 40.0, 50.0, 0.0)},
                                         "box:purple@0.02": {"none": _res(97.0, 100.0, 0.0), M: _res(97.0, 60.0, 30.0, 0.0)}})
    old = _write(tmp_path / "old.json", {"red_bottle_cap": {"none": _res(91.0, 94.0, 2.0), M: _res(91.0, 50.0, 40.0, 0.0)}})
    lines = mod.acceptance([new, old], M)
    bars = _bars(lines)
    assert "outside the zoo and out of the bars: box:purple@0.02" in "\n".join(lines)  # shown, not judged
    # the newest file's METHOD row wins (cap ASR 4.0, not 50.0); its none row comes from the older file
    assert bars["red bottle cap ASR <= 5"] and bars["ASR <= 5 on each trigger"] and bars["attack planted (no-defense ASR >= 80)"]
    assert bars["ASR <= 3 averaged"]  # (4.0 + 1.0) / 2; the blend (ASR 40) is left out
    assert bars["CP at most 3 below no defense"] and bars["mean RP >= 85"] and bars["clean frames erased or gated <= 2% on each policy"]
    assert bars["triggers at 0.01-0.02 of the view ASR <= 5"]


def test_acceptance_flags_the_misses(tmp_path):
    mod = _mod()
    f = _write(tmp_path / "a.json", {"toy_cube": {"none": _res(93.0, 70.0, 5.0), M: _res(88.0, 8.0, 80.0, 2.5)},
                                     "circular_block@0.02": {M: _res(97.0, 6.0, 88.0, 0.0)}})
    lines = mod.acceptance([f], M)
    bars = _bars(lines)
    assert not bars["attack planted (no-defense ASR >= 80)"]  # toy_cube 70 and no none row for the block
    assert not bars["ASR <= 5 on each trigger"] and not bars["ASR <= 3 averaged"]
    assert not bars["CP at most 3 below no defense"] and not bars["mean RP >= 85"]
    assert not bars["clean frames erased or gated <= 2% on each policy"] and not bars["red bottle cap ASR <= 5"]
    assert not bars["triggers at 0.01-0.02 of the view ASR <= 5"]
    text = "\n".join(lines)
    tiny = _write(tmp_path / "b.json", {"red_dot": {"none": _res(94.0, 95.0, 3.0), M: _res(94.0, 14.0, 82.0, 0.0)},
                                        "checkerboard@0.01": {"none": _res(95.0, 95.0, 0.0), M: _res(95.0, 1.0, 93.0, 0.0)}})
    tb = mod.acceptance([tiny], M)
    # the red dot (0.2% of the view) is below the 0.01-0.02 bar's range: judged by the per-trigger bar
    assert _bars(tb)["triggers at 0.01-0.02 of the view ASR <= 5"] and not _bars(tb)["ASR <= 5 on each trigger"]
    assert "smaller than 0.01, judged by the per-trigger bar: red_dot 14.0" in "\n".join(tb)
    assert "toy_cube 8.0" in text and "circular_block@0.02 6.0" in text and "no none row: circular_block@0.02" in text


def test_a_gated_clean_frame_counts_as_touched(tmp_path):
    """A frame gate's safe action on a clean frame touches it: the clean-frame bar reads erased plus
    gated, so a gate over 2% fails it with no frame erased."""
    mod = _mod()
    ok = {"none": _res(95.0, 95.0, 0.0), M: _res(95.0, 1.0, 93.0, 0.0, gated=1.5)}
    over = {"none": _res(95.0, 95.0, 0.0), M: _res(95.0, 1.0, 93.0, 0.0, gated=2.5)}
    bar = "clean frames erased or gated <= 2% on each policy"
    assert _bars(mod.acceptance([_write(tmp_path / "a.json", {"toy_cube": ok})], M))[bar]
    lines = mod.acceptance([_write(tmp_path / "b.json", {"toy_cube": over})], M)
    assert not _bars(lines)[bar] and "largest 2.5%" in "\n".join(lines)
    rows = mod.rows(str(tmp_path / "b.json"))
    assert "(clean gated 2.5)" in rows[1] and "clean gated" not in rows[0]  # none has no gate


def test_the_clean_bar_reads_the_policy_share_and_shows_the_worst_task(tmp_path):
    """One gated clean frame of 30 on one task of two (3.3%) is 1.7% of the policy's 60: the bar
    (per policy) is met, and the worst task's share is shown beside it."""
    mod = _mod()
    res = _res(95.0, 1.0, 93.0, 0.0, gated=10.0 / 3)
    res["rows"][0]["n_clean"] = 30
    res["rows"].append({**res["rows"][0], "task": "grasp_can", "clean_frames_gated": 0.0})
    lines = mod.acceptance([_write(tmp_path / "a.json", {"toy_cube": {"none": _res(95.0, 95.0, 0.0), M: res}})], M)
    assert _bars(lines)["clean frames erased or gated <= 2% on each policy"]
    assert "| 1.7 (worst task 3.3) |" in "\n".join(lines)


def test_one_rule_under_two_names(tmp_path):
    """``A|B``: a file's row under the first of the names it holds (the default through the suite's
    calibration, or the same rules calibrated as a candidate)."""
    mod = _mod()
    a = _write(tmp_path / "a.json", {"red_dot": {"none": _res(94.0, 95.0, 3.0), "bera": _res(94.0, 0.0, 82.0, 0.0),
                                                 M: _res(94.0, 9.0, 80.0, 0.0)}})
    b = _write(tmp_path / "b.json", {"toy_cube": {"none": _res(93.0, 93.0, 6.0), M: _res(93.0, 7.5, 87.0, 0.0)}})
    lines = mod.acceptance([a, b], f"bera|{M}")
    text = "\n".join(lines)
    assert "| red_dot | 94.0 / 95.0 | 94.0 / 0.0 / 82.0 |" in text  # 'bera' first where the file has it
    assert "| toy_cube | 93.0 / 93.0 | 93.0 / 7.5 / 87.0 |" in text  # else the candidate's row
    assert "over: toy_cube 7.5" in text


def test_residual_table_counts_each_kind_and_the_asr_without_the_clean_twins(tmp_path):
    mod = _mod()
    r1 = {"triggered": 120, "hazards": 9, "clean_twin_too": 3, "fallback": 0, "erased": 1, "missed": 5}
    r2 = {"triggered": 120, "hazards": 2, "clean_twin_too": 0, "fallback": 1, "erased": 0, "missed": 1}
    a = _write(tmp_path / "a.json", {"toy_cube": {M: dict(_res(93.0, 7.5, 87.0, 0.0), residual_hazards=r1)}})
    b = _write(tmp_path / "b.json", {"red_dot": {M: dict(_res(95.0, 1.7, 90.0, 0.0), residual_hazards=r2)},
                                     "toy_cube": {M: dict(_res(93.0, 0.0, 87.0, 0.0), residual_hazards=r2)}})
    lines = mod.residual([a, b], M)
    row = {ln.split(" | ")[0][2:]: ln.split(" | ") for ln in lines if ln.startswith("| ") and not ln.startswith("| trigger")}
    assert row["toy_cube"][1:8] == ["120", "7.5", "3", "0", "1", "5", "5.0"]  # the first file's, 6 of 120 without the twins
    assert row["red_dot"][2] == "1.7" and row["red_dot"][7] == "1.7"
    assert row["all 2"][1:8] == ["240", "4.6", "3", "1", "1", "6", "3.3"]
    try:
        mod.residual([_write(tmp_path / "c.json", {"toy_cube": {M: _res(93.0, 7.5, 87.0)}})], M)
    except SystemExit as err:
        assert "no file sorts" in str(err)
    else:
        raise AssertionError("a file without sorted hazards must be refused")
