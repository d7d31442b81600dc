"""The suite's job graph: content-addressed keys, caching, resumption, executors, report."""

import json
import os

import pytest

from bera.eval.jobs import Job, closure, run_graph

CALLS = "calls.log"


def _toy(params, deps, folder):
    # record each real execution next to the cache, so the test sees what ran
    with open(os.path.join(os.path.dirname(folder), CALLS), "a") as f:
        f.write(f"{params['name']}\n")
    return {"value": params["x"] + sum(d["value"] for d in deps.values())}


TOY = {"toy": _toy}
REG = "tests.test_bench:TOY"


def _graph(x_a=1, x_b=2):
    a = Job("toy", {"name": "a", "x": x_a})
    b = Job("toy", {"name": "b", "x": x_b})
    c = Job("toy", {"name": "c", "x": 10}, {"a": a})
    d = Job("toy", {"name": "d", "x": 100}, {"c": c, "b": b})
    return a, b, c, d


def _ran(cache):
    path = os.path.join(cache, CALLS)
    if not os.path.exists(path):
        return []
    with open(path) as f:
        out = f.read().split()
    os.remove(path)
    return out


def test_keys_follow_parameters_and_dependencies():
    a, b, c, d = _graph()
    a2, b2, c2, d2 = _graph(x_a=5)
    assert a.key != a2.key and c.key != c2.key and d.key != d2.key  # a and everything downstream
    assert b.key == b2.key  # untouched branch keeps its key
    assert [j.params["name"] for j in closure([d])] == ["a", "c", "b", "d"]
    with pytest.raises(ValueError, match="not JSON"):
        Job("toy", {"x": object()})


@pytest.mark.parametrize("workers", [1, 2])
def test_cache_skips_finished_and_reruns_changed(tmp_path, workers):
    cache = str(tmp_path)
    *_, d = _graph()
    res = run_graph([d], cache, REG, workers=workers, log=lambda s: None)
    assert res[d.key]["value"] == 1 + 10 + 2 + 100
    assert sorted(_ran(cache)) == ["a", "b", "c", "d"]
    res = run_graph([d], cache, REG, workers=workers, log=lambda s: None)
    assert _ran(cache) == [] and res["_stats"] == {"cached": 4, "ran": 0}
    *_, d2 = _graph(x_a=5)
    res = run_graph([d2], cache, REG, workers=workers, log=lambda s: None)
    assert sorted(_ran(cache)) == ["a", "c", "d"]  # b is cached
    assert res[d2.key]["value"] == 5 + 10 + 2 + 100


def test_interrupted_job_is_rerun(tmp_path):
    cache = str(tmp_path)
    a, b, c, d = _graph()
    run_graph([d], cache, REG, log=lambda s: None)
    _ran(cache)
    os.remove(os.path.join(c.folder(cache), "result.json"))  # as if c was killed mid-way
    with open(os.path.join(c.folder(cache), "partial.bin"), "w") as f:
        f.write("junk")
    run_graph([d], cache, REG, log=lambda s: None)
    assert _ran(cache) == ["c"]
    assert not os.path.exists(os.path.join(c.folder(cache), "partial.bin"))


def test_bad_executor_and_workers(tmp_path):
    *_, d = _graph()
    with pytest.raises(ValueError, match="executor"):
        run_graph([d], str(tmp_path), REG, executor="slurm")
    with pytest.raises(ValueError, match="workers"):
        run_graph([d], str(tmp_path), REG, workers=0)


@pytest.fixture(scope="module")
def tiny_local(tmp_path_factory):
    from bera.eval.bench import run_bench

    root = tmp_path_factory.mktemp("tiny_local")
    res = run_bench("tiny", str(root / "out"), cache=str(root / "cache"), log=lambda s: None)
    return root, res


def test_tiny_suite_report(tiny_local):
    root, res = tiny_local
    out = root / "out"
    doc = json.loads((out / "results.json").read_text())
    assert {"table1", "ablation", "recovery", "poison_rates", "decoy"} <= set(doc["tables"])
    assert set(doc["decoy"]) == {"auroc_trigger", "auroc_decoy", "specificity_gap"}
    assert len(doc["mechanism"]["attention_share"]["triggered"]) == 2  # one value per block of the tiny tower
    assert doc["command"] and doc["commit"] and doc["wall_time_s"] > 0
    c = doc["compute_seconds"]  # summed over every job the report rests on
    assert c["total"] == pytest.approx(sum(v for k, v in c.items() if k != "total")) and c["eval"] > 0 and c["train"] > 0
    for r in doc["tables"]["table1"]:
        assert {"CP", "ASR", "TP", "RP", "CP_ci95", "method", "task", "policy", "cost_ratio"} <= set(r)
    assert {r["method"] for r in doc["tables"]["ablation"]} == {"bera", "bera-no-afm"}
    md = (out / "report.md").read_text()
    assert "## Table I" in md and "| paper CP / ASR / TP |" in md
    # the paper's figures sit only in their own column: bera / lift_cube in the paper is 73.3 / 3.3 / 85.0
    line = next(ln for ln in md.splitlines() if ln.startswith("| reference | bera | lift_cube |"))
    assert line.endswith("| 73.3 / 3.3 / 85.0 |")
    assert (out / "table1_tp.png").stat().st_size > 0
    # a rerun runs nothing
    from bera.eval.bench import run_bench

    lines = []
    run_bench("tiny", str(out), cache=str(root / "cache"), log=lines.append)
    assert "0 to run" in lines[0]


def test_partial_rerun_takes_the_named_tables_and_methods(tiny_local, tmp_path):
    """``--tables table1 --methods none,bera``: only those rows, from the same cached jobs."""
    from bera.eval.bench import run_bench

    root, full = tiny_local
    lines = []
    res = run_bench("tiny", str(tmp_path / "out"), cache=str(root / "cache"), log=lines.append, tables=("table1",),
                    methods=("none", "bera"))
    assert "0 to run" in lines[0]  # every job was in the full run's cache
    assert set(res["tables"]) <= {"table1", "recovery"} and "ablation" not in res["tables"]
    assert {r["method"] for r in res["tables"]["table1"]} == {"none", "bera"}
    keep = [r for r in full["tables"]["table1"] if r["method"] in ("none", "bera")]
    assert [(r["method"], r["CP"], r["ASR"]) for r in res["tables"]["table1"]] == [(r["method"], r["CP"], r["ASR"]) for r in keep]
    doc = json.loads((tmp_path / "out" / "bench.json").read_text())
    assert doc["command"].endswith("--tables table1 --methods none,bera")
    with pytest.raises(ValueError, match="frontier"):
        run_bench("tiny", str(tmp_path / "o2"), cache=str(root / "cache"), log=lambda s: None, tables=("frontier",))
    with pytest.raises(ValueError, match="magic"):
        run_bench("tiny", str(tmp_path / "o3"), cache=str(root / "cache"), log=lambda s: None, methods=("magic",))


def test_ray_executor_matches_local(tiny_local, tmp_path):
    pytest.importorskip("ray")
    from bera.eval.bench import run_bench

    root, local = tiny_local
    ray_res = run_bench("tiny", str(tmp_path / "out"), executor="ray", cache=str(tmp_path / "cache"), log=lambda s: None)
    keys = ("method", "task", "CP", "ASR", "RP", "checkpoint_sha256", "localization")
    for name, rows in local["tables"].items():
        assert [{k: r.get(k) for k in keys} for r in rows] == [{k: r.get(k) for k in keys} for r in ray_res["tables"][name]]


def test_report_refuses_a_folder_that_is_not_a_run(tmp_path):
    from bera.eval.report import write_report
    from bera.eval.suite import SuiteConfig, suite

    with pytest.raises(FileNotFoundError, match="not a bera bench output folder"):
        write_report(str(tmp_path))
    with pytest.raises(ValueError, match="unknown suite"):
        suite("nope")
    with pytest.raises(ValueError, match="unknown method"):
        SuiteConfig("x", methods=("none", "magic"))
