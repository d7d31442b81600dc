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


def run_bench(name: str, out: str | None = None, executor: str = "local", workers: int = 1, cache: str | None = None,
              command: str | None = None, log=print) -> dict:
    """Run suite `name` into `out` (manifest, bench.json, report); returns the results."""
    cfg = suite(name)
    out = out or os.path.join("runs", "bench", name)
    cache = os.path.abspath(cache or os.path.join("runs", "cache"))
    os.makedirs(out, exist_ok=True)
    graph = Graph(cfg).build()
    with open(os.path.join(out, "manifest.json"), "w") as f:
        json.dump(graph.manifest(cache), f, indent=1)
    t0 = time.perf_counter()
    results = run_graph(graph.jobs(), cache, "bera.eval.steps:JOBS", executor=executor, workers=workers, log=log)
    wall = time.perf_counter() - t0
    compute: dict[str, float] = {}
    for job in closure(graph.jobs()):  # every job the report rests on, run now or cached earlier
        compute[job.kind] = compute.get(job.kind, 0.0) + load_result(job, cache).get("seconds", 0.0)
    with open(os.path.join(out, "bench.json"), "w") as f:
        json.dump({"command": command or f"bera bench --suite {name} --executor {executor} --workers {workers}",
                   "commit": _commit(), "wall_time_s": wall,
                   "compute_seconds": {"total": sum(compute.values()), **compute}, "jobs": results["_stats"], "executor": executor,
                   "python": sys.version.split()[0]}, f, indent=1)
    res = write_report(out)
    log(f"{results['_stats']['ran']} jobs ran, {results['_stats']['cached']} cached, in {wall:.0f} s; "
        f"wrote {out}/report.md and {out}/results.json")
    return res
