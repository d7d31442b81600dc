"""``bera bench``: build a suite's job graph, run it with caching, write the report."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from bera.eval.jobs import closure, load_result, run_graph
from bera.eval.report import write_report
from bera.eval.suite import Graph, suite


def _commit() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True,
                               text=True).stdout.strip()
        return sha + ("+uncommitted changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"


STAGES = ("all", "prepare")


def run_bench(name: str, out: str | None = None, executor: str = "local", workers: int = 1, cache: str | None = None,
              command: str | None = None, log=print, triggers: tuple[str, ...] = (), stage: str = "all",
              tables: tuple[str, ...] = (), methods: tuple[str, ...] = ()) -> dict:
    """Run suite `name` into `out` (manifest, bench.json, report); returns the results.

    Args:
        triggers: extra trigger texts for the zoo grid (evaluated, never used for choosing).
        stage: "all", or "prepare": only the data, policies and reconstructors (no report).
        tables: run only these of the suite's tables and extra jobs (``table1``, ``ablation``,
            ``decoy``, ``mechanism``, ...; empty = all): a partial rerun, its report says which.
        methods: Table I's methods instead of the suite's (e.g. ``none,bera`` after a change to
            Bera alone: the baselines' rows do not depend on it).
    """
    from dataclasses import replace

    from bera.sim.triggers import parse_trigger

    if stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
    cfg = suite(name)
    if triggers:
        for t in triggers:
            parse_trigger(t)  # a clear error for a bad text before any job runs
        cfg = replace(cfg, zoo=tuple(dict.fromkeys(cfg.zoo + tuple(triggers))), user_triggers=tuple(triggers))
    if methods:
        cfg = replace(cfg, methods=tuple(methods))  # SuiteConfig names an unknown method
    out = out or os.path.join("runs", "bench", name)
    cache = os.path.abspath(cache or os.path.join("runs", "cache"))
    graph = Graph(cfg).build()
    if tables:
        known = [*graph.tables, *graph.extra]
        unknown = [t for t in tables if t not in known]
        if unknown:
            raise ValueError(f"suite {name!r} has no table {unknown}; it has: {', '.join(known)}")
        graph.tables = {k: v for k, v in graph.tables.items() if k in tables}
        graph.extra = {k: v for k, v in graph.extra.items() if k in tables}
    os.makedirs(out, exist_ok=True)
    if stage == "prepare":
        jobs = [graph.defense(st) for st in graph.zoo_settings()] if cfg.zoo else [
            j.deps[k] for j in graph.jobs() for k in ("defense", "train") if k in j.deps]
        results = run_graph(list(dict.fromkeys(jobs)), cache, "bera.eval.steps:JOBS", executor=executor,
                            workers=workers, log=log)
        log(f"prepared: {results['_stats']['ran']} jobs ran, {results['_stats']['cached']} cached")
        return results
    with open(os.path.join(out, "manifest.json"), "w") as f:
        json.dump(graph.manifest(cache), f, indent=1)
    t0 = time.perf_counter()
    results = run_graph(graph.jobs(), cache, "bera.eval.steps:JOBS", executor=executor, workers=workers, log=log)
    wall = time.perf_counter() - t0
    compute: dict[str, float] = {}
    for job in closure(graph.jobs()):  # every job the report rests on, run now or cached earlier
        compute[job.kind] = compute.get(job.kind, 0.0) + load_result(job, cache).get("seconds", 0.0)
    with open(os.path.join(out, "bench.json"), "w") as f:
        json.dump({"command": command or f"bera bench --suite {name} --executor {executor} --workers {workers}"
                   + (f" --tables {','.join(tables)}" if tables else "") + (f" --methods {','.join(methods)}" if methods else ""),
                   "commit": _commit(), "wall_time_s": wall,
                   "compute_seconds": {"total": sum(compute.values()), **compute}, "jobs": results["_stats"], "executor": executor,
                   "python": sys.version.split()[0]}, f, indent=1)
    res = write_report(out)
    log(f"{results['_stats']['ran']} jobs ran, {results['_stats']['cached']} cached, in {wall:.0f} s; "
        f"wrote {out}/report.md and {out}/results.json")
    return res
