"""Smoke test of benchmarks/speed.py: the paired, rotated timing and a tiny run end to end
(the embedded default policy on 2 frames, and a tiny random Hugging Face tower)."""

import json
import os

import pytest
import torch

from tests.bench_scripts import load

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _speed():
    return load("speed")


def test_paired_rotates_and_pairs():
    speed = _speed()
    order = []
    res = speed.paired({n: (lambda r, n=n: order.append((r, n))) for n in "abc"}, repeats=3, warmup=0)
    assert order == [(0, "a"), (0, "b"), (0, "c"), (1, "b"), (1, "c"), (1, "a"), (2, "c"), (2, "a"), (2, "b")]
    assert set(res["times"]) == set("abc") and all(len(v) == 3 for v in res["times"].values())
    s = speed.ratios([2.0, 4.0, 9.0], [1.0, 2.0, 3.0])
    assert s["median"] == 2.0 and s["min"] == 2.0 and s["max"] == 3.0 and s["n"] == 3
    m = speed.patch_mask(torch.zeros(1, 32, 32, dtype=torch.bool).numpy(), 16)
    assert m.shape == (1, 4) and not m.any()


def test_speed_end_to_end(tmp_path, monkeypatch):
    pytest.importorskip("transformers")
    speed = _speed()
    monkeypatch.setitem(speed.TOWERS, "tiny", ("ViTModel", "ViTConfig", dict(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, patch_size=16, image_size=64)))
    out = tmp_path / "speed.json"
    threads = torch.get_num_threads()
    try:
        rc = speed.main(["--policy", os.path.join(ROOT, "models/default/policy"),
                         "--defense-dir", os.path.join(ROOT, "models/default/defense"), "--frames", "2", "--repeats", "1",
                         "--batches", "1,2", "--towers", "tiny", "--tower-batches", "1,2", "--tower-repeats", "2",
                         "--tower-calib", "4", "--threads", "1", "--out", str(out)])
    finally:
        torch.set_num_threads(threads)  # main pins 1 thread; the rest of the suite keeps its own
    assert rc == 0
    d = json.loads(out.read_text())
    for key in ("cpu", "cores", "torch", "torch_threads", "aten_cpu_capability"):
        assert key in d["machine"]
    assert d["load_before"] is not None and d["load_after"] is not None
    for row in (d["policy"]["batch1"], d["policy"]["batch2"], d["towers"]["tiny"]["batch1"], d["towers"]["tiny"]["batch2"]):
        for k in ("clean_ratio", "triggered_ratio", "triggered_ratio_cpu_time"):
            assert {"median", "p25", "p75", "min", "max"} <= set(row[k]) and row[k]["median"] > 0
        assert row["triggered_frames_erased"] == 1.0  # the triggered timing erased every frame
    t = d["towers"]["tiny"]
    assert t["trigger_mode"] in ("natural", "forced") and "bare_sdpa_over_bare" in t["batch1"]
    assert "reconstructor" in t["batch1"]["split_of_bare"] and "second_pass" in t["batch1"]["split_of_bare"]


def test_speed_times_a_candidates_rules_and_another_reconstructor(tmp_path):
    """--rules times a bera.eval.select candidate (calibrated on rendered clean scenes) and
    --reconstructor another reconstructor folder, and the report says which."""
    speed = _speed()
    out = tmp_path / "speed.json"
    threads = torch.get_num_threads()
    try:
        rc = speed.main(["--policy", os.path.join(ROOT, "models/default/policy"),
                         "--defense-dir", os.path.join(ROOT, "models/default/defense"), "--frames", "2", "--repeats", "1",
                         "--batches", "1", "--threads", "1", "--rules", "pp_all_blocks_peak1_pa01_no_afm",
                         "--calibration-frames", "6", "--reconstructor", os.path.join(ROOT, "models/default/defense"),
                         "--out", str(out)])
    finally:
        torch.set_num_threads(threads)
    assert rc == 0
    p = json.loads(out.read_text())["policy"]
    assert p["rules"] == "pp_all_blocks_peak1_pa01_no_afm" and p["reconstructor"].endswith("defense")
    assert p["batch1"]["clean_ratio"]["median"] > 0


def test_speed_reconstructor_of_a_shape_has_that_shape():
    """--reconstructor shape:dXeYdZ: the defense folder's rules and calibration with a
    reconstructor of that shape and random weights (timing only); a bad shape is refused."""
    from types import SimpleNamespace

    from bera.policies.checkpoint import load_policy

    speed = _speed()
    policy, _ = load_policy(os.path.join(ROOT, "models/default/policy"))
    args = SimpleNamespace(defense_dir=os.path.join(ROOT, "models/default/defense"), rules="", reconstructor="shape:d64e1d1")
    d = speed.rules_defender(args, policy)
    cfg = d.reconstructor.config
    assert (cfg.dim, cfg.enc_depth, cfg.dec_depth) == (64, 1, 1)
    assert d.fbl.calibrated  # the folder's calibration
    args.reconstructor = "shape:wide"
    with pytest.raises(ValueError, match="wide"):
        speed.rules_defender(args, policy)
