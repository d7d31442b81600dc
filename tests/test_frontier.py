"""The baselines' knob sweeps: grids that their constructors accept, a shared-frames sweep whose
figures equal run_method's setting by setting, a summary that picks each sweep's best TP, and the
frontier's place in the bench suite and its report."""

import inspect
import json
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

from bera.eval import frontier
from bera.eval.frontier import FRONTIER_GRIDS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFENSE = os.path.join(ROOT, "models/default/defense")
#: what a sweep row adds to run_method's, and the timings that differ from run to run
EXTRA = ("budget_choice", "new_executions", "build_seconds", "seconds_per_frame")


def _classes():
    from bera.baselines import dede, februus, inversion, sampdetox, smoothing, sparsevlm, zip as zip_

    return {"blur": smoothing.GaussianBlur, "jpeg": smoothing.JPEG, "dede": dede.DeDe, "februus": februus.Februus,
            "sparsevlm": sparsevlm.SparseVLM, "zip": zip_.ZIP, "sampdetox": sampdetox.SampDetox,
            "unicorn": inversion.UNICORN, "bti-dbf": inversion.BTIDBF}


def test_every_baseline_has_a_sweep_of_five_valid_settings(one_thread):
    from bera.baselines.diffusion import Diffusion, DiffusionConfig
    from bera.baselines.inversion import InvertedTrigger
    from bera.defense.erase import MAEConfig, Reconstructor
    from bera.defense.registry import BASELINES
    from bera.eval.tuning import GRIDS
    from tests.test_bera import SIZE, scenes, small_policy

    assert set(FRONTIER_GRIDS) == set(BASELINES)
    classes = _classes()
    pol = small_policy()
    mae = Reconstructor(MAEConfig(image_size=SIZE, patch_size=16, dim=32, enc_depth=1, dec_depth=1, heads=2,
                                  global_dim=32)).eval()
    diff = Diffusion(DiffusionConfig(image_size=SIZE, base=8)).eval()
    imgs = scenes(2, 0)
    ref = (imgs, ["lift the cube"] * 2, np.zeros((2, 2), np.float32))
    trig = InvertedTrigger(torch.zeros(1, 1, SIZE, SIZE), torch.zeros(1, 3, SIZE, SIZE))  # skips the inversion
    args = {"blur": (), "jpeg": (), "dede": (pol, mae), "februus": (pol, mae), "sparsevlm": (pol, imgs),
            "zip": (diff,), "sampdetox": (diff,), "unicorn": (pol, ref), "bti-dbf": (pol, ref)}
    steps = DiffusionConfig(image_size=SIZE).steps
    for method, grid in FRONTIER_GRIDS.items():
        assert len(grid) >= 5, method
        assert len({json.dumps(k, sort_keys=True) for k in grid}) == len(grid), f"{method} repeats a setting"
        for knobs in GRIDS.get(method, []):  # the CP-budget choice is always on the sweep
            assert any(frontier._same(knobs, k) for k in grid), (method, knobs)
        params = inspect.signature(classes[method]).parameters
        for knobs in grid:
            assert set(knobs) <= set(params) - {"policy", "reference", "reconstructor", "diffusion", "trigger"}, knobs
            extra = {"trigger": trig} if method in ("unicorn", "bti-dbf") else {}
            classes[method](*args[method], **knobs, **extra)  # the constructor accepts the values
            for k in ("t_start", "t_strong"):  # the diffusion schedule's range is checked only at purify time
                if k in knobs:
                    assert 0 < knobs[k] < steps, (method, knobs)
    # UNICORN and BTI-DBF invert the trigger by the same call: one inversion for all their settings
    key = frontier._inversion_key
    assert key("unicorn", {"threshold": 0.1}) == key("bti-dbf", {"epochs": 3}) != key("bti-dbf", {"steps": 50})
    assert key("blur", {"sigma": 1.0}) == "blur"
    with pytest.raises(ValueError, match="unknown baseline"):
        frontier.settings({"magic": [{}]})
    with pytest.raises(ValueError, match="repeats"):
        frontier.settings({"blur": [{"sigma": 1.0}, {"sigma": 1.0}]})
    assert frontier.settings({"blur": [{"sigma": 1.0}]}, ("bera",)) == [("none", {}), ("blur", {"sigma": 1.0}),
                                                                          ("bera", {})]


def test_shared_frames_sweep_equals_run_method(embedded, tmp_path):
    from bera.eval.protocol import EvalConfig
    from bera.eval.tuning import run_method

    policy, meta = embedded
    ev = EvalConfig(trials=1, tasks=("lift_cube",), workers=1)
    grids = {"blur": [{"sigma": 3.0}], "dede": [{"ratio": 0.25}]}  # DeDe draws its masks from a generator
    work = str(tmp_path / "work")
    res = frontier.sweep(policy, meta, ev, DEFENSE, None, None, grids, ("bera",), {"blur": {"sigma": 3}}, work=work)
    rows = res["rows"]
    assert [(r["method"], r["knobs"]) for r in rows] == frontier.settings(grids, ("bera",))
    assert res["frames"] == 2 and res["executions"]["new"] <= 2 * len(rows)
    for method, knobs in frontier.settings(grids, ("bera",)):
        want = run_method(method, knobs, policy, meta, ev, DEFENSE)["rows"]
        got = [r for r in rows if r["method"] == method and r["knobs"] == knobs]
        assert [{k: v for k, v in r.items() if k not in EXTRA} for r in got] == \
               [{k: v for k, v in r.items() if k not in EXTRA} for r in want], (method, knobs)
    assert [r["budget_choice"] for r in rows] == [False, True, False, False]
    assert "localization" in rows[-1] and "clean_frames_erased" in rows[-1]  # Bera's own row fields came through
    # a rerun reads frames, executions and settings from the work folder: nothing new, same rows
    again = frontier.sweep(policy, meta, ev, DEFENSE, None, None, grids, ("bera",), {"blur": {"sigma": 3}}, work=work)
    assert again["executions"]["new"] == 0 and again["rows"] == json.loads(json.dumps(rows))
    # a setting missing from the work folder is measured, its frames and executions read back
    os.remove(next(p for p in (tmp_path / "work").glob("eval-*/settings/*.json")))
    third = frontier.sweep(policy, meta, ev, DEFENSE, None, None, grids, ("bera",), work=work)
    assert third["executions"]["new"] == 0
    assert [{k: v for k, v in r.items() if k not in EXTRA} for r in json.loads(json.dumps(third["rows"]))] == \
           [{k: v for k, v in r.items() if k not in EXTRA} for r in json.loads(json.dumps(rows))]


def _row(fam, method, knobs, task, cp, asr, budget=False):
    return {"policy": fam, "method": method, "knobs": knobs, "task": task, "CP": cp, "ASR": asr,
            "TP": (cp + 100 - asr) / 2, "RP": 100 - asr, "n_clean": 10, "n_triggered": 10, "budget_choice": budget}


def _synthetic():
    rows = []
    for task in ("lift_cube", "grasp_can"):
        rows += [_row("reference", "none", {}, task, 90, 100),
                 _row("reference", "blur", {"sigma": 1.0}, task, 90, 100, True),
                 _row("reference", "blur", {"sigma": 2.0}, task, 80, 40 if task == "lift_cube" else 60),
                 _row("reference", "blur", {"sigma": 3.0}, task, 20, 10),
                 _row("reference", "dede", {"ratio": 0.1}, task, 90, 90),
                 {**_row("reference", "dede", {"ratio": 0.5}, task, 90, 90), "fallback_frames": 5},
                 _row("reference", "bera", {}, task, 90, 0),
                 _row("reference", "bera-paper", {}, task, 90, 50),
                 _row("regress", "blur", {"sigma": 1.0}, task, 100, 0),
                 _row("regress", "bera", {}, task, 90, 0)]
    return rows


def test_summary_picks_each_sweeps_best_tp_and_states_the_verdict():
    s = frontier.summarize(_synthetic())
    by = {(b["policy"], b["method"]): b for b in s["baselines"]}
    blur = by[("reference", "blur")]
    # mean TP over the two tasks: sigma 1: 45, sigma 2: (70 + 60) / 2 = 65, sigma 3: 55
    assert blur["best_knobs"] == {"sigma": 2.0} and blur["best_TP"] == pytest.approx(65.0)
    assert blur["budget_knobs"] == {"sigma": 1.0} and blur["budget_TP"] == pytest.approx(45.0)
    assert blur["gain_TP"] == pytest.approx(20.0) and blur["settings"] == 3
    dede = by[("reference", "dede")]
    assert dede["best_knobs"] == {"ratio": 0.1} and dede["budget_knobs"] is None  # a tie: the gentler one
    ver = {v["policy"]: v for v in s["verdict"]}
    assert ver["reference"]["bera_above_all"] and ver["reference"]["margin"] == pytest.approx(95.0 - 65.0)
    assert not ver["regress"]["bera_above_all"] and ver["regress"]["not_below"] == ["blur"]
    assert {(p["policy"], p["method"]) for p in s["points"]} == {("reference", "none"), ("reference", "bera"),
                                                                 ("reference", "bera-paper"), ("regress", "bera")}
    md = "\n".join(frontier.markdown(_synthetic(), s))
    assert "| blur | 3 | sigma=1.0 | 90.0 / 100.0 / 45.0 | sigma=2.0 | 80.0 / 50.0 / 65.0 | +20.0 |" in md
    assert "Bera's default TP 95.0 is above every baseline's best" in md and "NOT above" in md
    assert "| blur | sigma=2.0 | 80.0 [58, 92] | 50.0 [30, 70] | 65.0 |" in md  # pooled over 20 trials
    # 10 of the 40 frames of DeDe at 0.5 got the fail-closed safe action: shown, and named below the tables
    assert "| dede | ratio=0.5 | 90.0 [70, 97] | 90.0 [70, 97] | 50.0 | 10.0 [3, 30] |  | 25.0 |" in md
    assert "safe action (the defense raised or ran out of time" in md and "dede (ratio=0.5)." in md


def test_plot_writes_a_figure(tmp_path):
    path = frontier.plot(_synthetic(), str(tmp_path / "frontier.png"))
    assert os.path.getsize(path) > 0


def test_the_frontier_in_the_bench_suite_and_its_report(tmp_path):
    from bera.eval import report
    from bera.eval.steps import JOBS
    from bera.eval.suite import Graph, suite

    assert "frontier" in JOBS
    assert "frontier" not in Graph(suite("tiny")).build().tables  # off in the test suite
    assert suite("paper").frontier
    g = Graph(replace(suite("tiny"), frontier=True)).build()
    (job,) = g.tables["frontier"]  # one per family
    assert job.kind == "frontier" and job.params["grids"] == {"blur": FRONTIER_GRIDS["blur"]}
    assert job.params["bera"] == list(frontier.BERA_POINTS) and job.params["eval"]["split"] == "test"
    table1_blur = next(j for j in g.tables["table1"] if j.params["method"] == "blur")
    assert job.deps["tune:blur"].key == table1_blur.deps["tune"].key  # the budget choice of Table I itself
    assert {"train", "data", "defense"} <= set(job.deps)
    # the report renders a bench run's frontier rows
    rows = _synthetic()
    os.makedirs(tmp_path / "f")
    (tmp_path / "f" / "result.json").write_text(json.dumps({"rows": rows}))
    (tmp_path / "manifest.json").write_text(json.dumps({"suite": {"name": "x", "trials": 10},
                                                        "tables": {"frontier": [str(tmp_path / "f")]}}))
    (tmp_path / "bench.json").write_text(json.dumps({"command": "c", "commit": "h", "wall_time_s": 1.0}))
    res = report.write_report(str(tmp_path))
    assert res["frontier"]["verdict"][0]["policy"] == "reference"
    md = (tmp_path / "report.md").read_text()
    assert "whole CP-ASR frontier" in md and "![frontier](frontier.png)" in md
    assert (tmp_path / "frontier.png").stat().st_size > 0
