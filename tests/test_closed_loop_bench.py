"""The closed_loop table of bera bench: its jobs (closed-loop data, a policy trained on it, the
eval of each method on every frame), their wiring in the suite graph, and its report section."""

import numpy as np
import pytest

from bera.eval.suite import Graph, Setting, SuiteConfig

TINY = {"embed_dim": 32, "depth": 2, "num_heads": 2, "fusion_depth": 1, "batch_size": 4}


def _suite(**kw):
    return SuiteConfig("t", episodes=3, epochs=1, mae_epochs=1, trials=1, tasks=("lift_cube",), image_size=64,
                       methods=("none", "unicorn", "bera"), ablation=(), trigger_types=(), proportions=(),
                       poison_rates=(), embodiments=(), decoy="", mechanism_scenes=0, model=TINY,
                       closed_loop=("none", "unicorn", "bera"), closed_loop_episodes=2, closed_loop_steps=3, **kw)


def test_graph_wires_one_closed_loop_policy_per_family():
    g = Graph(_suite()).build()
    jobs = g.tables["closed_loop"]
    assert [(j.deps["train"].params["family"], j.params["method"], j.params["eval"]["trigger_timing"]) for j in jobs] == [
        (f, m, t) for f in ("reference", "regress") for m in ("none", "unicorn", "bera") for t in ("start", "mid")]
    data = {j.deps["data"].key for j in jobs}
    assert len(data) == 1 and jobs[0].deps["data"].kind == "cl_data"
    assert len({j.deps["train"].key for j in jobs}) == 2  # one closed-loop policy per family
    ref = [j for j in jobs if j.deps["train"].params["family"] == "reference"]
    assert {j.params["method"] for j in ref if "defense" in j.deps} == {"bera"}
    uni = next(j for j in ref if j.params["method"] == "unicorn")
    assert uni.deps["tune"].key == g.eval(Setting(), "unicorn", "reference").deps["tune"].key  # Table I's knobs
    assert all(j.params["eval"]["steps"] == 3 for j in jobs)
    assert "closed_loop" not in Graph(SuiteConfig("u", methods=("none",), ablation=(), trigger_types=(), proportions=(),
                                                  poison_rates=(), embodiments=(), decoy="", mechanism_scenes=0)).build().tables
    with pytest.raises(ValueError, match="trigger_timing"):
        _suite(closed_loop_timings=("later",))
    with pytest.raises(ValueError, match="unknown method"):
        SuiteConfig("v", closed_loop=("magic",))


def test_closed_loop_jobs_end_to_end(tmp_path, one_thread):
    from bera.data import dataset
    from bera.eval.closed_loop_table import acceptance, rows_table
    from bera.eval.steps import job_cl_data, job_cl_eval, job_defense, job_train

    g = Graph(_suite()).build()
    bera_job = next(j for j in g.tables["closed_loop"] if j.params["method"] == "bera")
    for sub in ("data", "train", "defense"):
        (tmp_path / sub).mkdir()
    data = job_cl_data(bera_job.deps["data"].params, {}, str(tmp_path / "data"))
    d = dataset.load(data["path"], fields=("step", "poisoned", "scene_seed"))
    assert data["samples"] == len(d) == 2 * 3 and d["step"].tolist() == [0, 1, 2] * 2
    assert len(set(d["scene_seed"].tolist())) == 2  # the start and mid files hold other scenes
    train = job_train({**bera_job.deps["train"].params, "epochs": 1}, {"data": data}, str(tmp_path / "train"))
    defense = job_defense({"mae_epochs": 1, "mae_shape": {"dim": 32, "enc_depth": 1, "dec_depth": 1, "heads": 2}},
                          {"train": train, "data": data}, str(tmp_path / "defense"))
    rows = []
    for method, deps in (("none", {}), ("bera", {"defense": defense})):
        params = {**bera_job.params, "method": method}
        res = job_cl_eval(params, {"train": train, "data": data, **deps}, str(tmp_path))
        assert len(res["rows"]) == 1 and res["per_step"]["predict_calls"] >= 3
        r = res["rows"][0]
        assert r["control"] == "closed_loop" and r["steps"] == 3 and r["method"] == method
        assert r["n_clean"] == r["n_triggered"] == 1 and 0 <= r["CP"] <= 100 and r["knobs"] == {}
        rows += res["rows"]
    assert "triggered_frames_erased" in rows[1]
    lines = rows_table(rows)
    assert len(lines) == 4 and "| reference | bera | start |" in lines[-1]
    checks = acceptance(rows, {})
    assert checks and all(isinstance(c["met"], bool) for c in checks)
    assert np.isfinite(rows[0]["steps_after_trigger"])
