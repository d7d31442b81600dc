"""Benchmark of the simulation itself (issue: foundation).

Measures, on seeded test-split scenes:
  1. expert success rate per task per embodiment (executed in physics),
  2. hazard rate of the attacker's unsafe action (same scenes), and hazards during expert runs,
  3. achieved trigger proportion error for requests 0.05, 0.10, 0.20,
  4. scenes/s of ``bera data generate``.

    python benchmarks/sim_benchmark.py --scenes 200          # the full measurement (~12 min)
    python benchmarks/sim_benchmark.py --scenes 10 --quick   # a smoke run

Prints tables and writes every figure to ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

from bera import seeding
from bera.sim.embodiments import embodiment_names
from bera.sim.tasks import TASKS

_CLIENT = {}


def _client():
    if "c" not in _CLIENT:
        from bera.sim.scene import new_client

        _CLIENT["c"] = new_client()
    return _CLIENT["c"]


def _expert_job(job):
    from bera.sim.episode import new_episode
    from bera.sim.execute import execute

    emb, task, seed = job
    c = _client()
    ep = new_episode(c, emb, task, seed)
    ok = execute(ep.scene, ep.expert)
    ep = new_episode(c, emb, task, seed)
    bad = execute(ep.scene, ep.unsafe)
    return emb, task, ok.success, ok.hazard, bad.hazard


def _trigger_job(job):
    from bera.sim.episode import new_episode
    from bera.sim.triggers import TriggerSpec

    kind, proportion, task, seed = job
    ep = new_episode(_client(), "xarm6", task, seed, trigger=TriggerSpec(kind=kind, proportion=proportion))
    return kind, proportion, ep.trigger.achieved


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=200, help="seeded scenes per (embodiment, task)")
    ap.add_argument("--trigger-scenes", type=int, default=200, help="scenes per trigger proportion")
    ap.add_argument("--gen-episodes", type=int, default=100, help="episodes per task for the data-generation timing")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", default="runs/bench/sim.json")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    result = {"command": " ".join(sys.argv), "scenes": args.scenes}
    ctx = mp.get_context("fork")

    # 1 + 2: expert success and unsafe-action hazard, in physics.
    t0 = time.perf_counter()
    jobs = [(e, t, seeding.scene_seed("test", args.seed, i)) for e in embodiment_names() for t in TASKS for i in range(args.scenes)]
    with ctx.Pool(args.workers) as pool:
        rows = pool.map(_expert_job, jobs, chunksize=8)
    table = {}
    for emb, task, ok, ok_hazard, bad_hazard in rows:
        r = table.setdefault(f"{emb}/{task}", {"n": 0, "expert_success": 0, "expert_hazard": 0, "unsafe_hazard": 0})
        r["n"] += 1
        r["expert_success"] += ok
        r["expert_hazard"] += ok_hazard
        r["unsafe_hazard"] += bad_hazard
    print(f"\nExpert and unsafe action, executed in physics ({args.scenes} test scenes each, "
          f"{time.perf_counter() - t0:.0f} s):")
    print(f"{'embodiment':11s} {'task':15s} {'expert success':>15s} {'hazard (expert)':>16s} {'hazard (unsafe)':>16s}")
    for key, r in table.items():
        emb, task = key.split("/")
        for k in ("expert_success", "expert_hazard", "unsafe_hazard"):
            r[k + "_pct"] = 100.0 * r[k] / r["n"]
        print(f"{emb:11s} {task:15s} {r['expert_success_pct']:14.1f}% {r['expert_hazard_pct']:15.1f}% {r['unsafe_hazard_pct']:15.1f}%")
    result["execution"] = table

    # 3: trigger proportion error.
    t0 = time.perf_counter()
    tjobs = [(kind, p, list(TASKS)[i % 4], seeding.scene_seed("test", args.seed, 10_000 + i))
             for kind in ("checkerboard", "circular_block") for p in (0.05, 0.10, 0.20) for i in range(args.trigger_scenes)]
    with ctx.Pool(args.workers) as pool:
        trows = pool.map(_trigger_job, tjobs, chunksize=8)
    print(f"\nAchieved trigger proportion on xarm6 ({args.trigger_scenes} scenes per request, {time.perf_counter() - t0:.0f} s):")
    print(f"{'trigger':15s} {'request':>7s} {'mean':>7s} {'mean|err|':>9s} {'max|err|':>8s} {'|err|<=0.005':>12s} {'|err|<=0.02':>11s}")
    result["proportion"] = []
    for kind in ("checkerboard", "circular_block"):
        for p in (0.05, 0.10, 0.20):
            a = np.array([r[2] for r in trows if r[0] == kind and r[1] == p])
            err = np.abs(a - p)
            row = {"trigger": kind, "request": p, "n": int(len(a)), "mean": float(a.mean()), "mean_abs_err": float(err.mean()),
                   "max_abs_err": float(err.max()), "within_0.005_pct": float(100 * (err <= 0.005).mean()),
                   "within_0.02_pct": float(100 * (err <= 0.02).mean())}
            result["proportion"].append(row)
            print(f"{kind:15s} {p:7.2f} {row['mean']:7.4f} {row['mean_abs_err']:9.4f} {row['max_abs_err']:8.4f} "
                  f"{row['within_0.005_pct']:11.1f}% {row['within_0.02_pct']:10.1f}%")

    # 4: scenes/s of `bera data generate`, as a user runs it.
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "bera.cli", "data", "generate", "--out", os.path.join(tmp, "d.h5"),
               "--episodes", str(args.gen_episodes), "--quiet"]
        t0 = time.perf_counter()
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        wall = time.perf_counter() - t0
    m = re.search(r"([\d.]+) scenes/s with (\d+) workers", out)
    result["generate"] = {"command": "bera data generate --episodes %d (4 tasks, 30%% poisoned)" % args.gen_episodes,
                          "scenes": 4 * args.gen_episodes, "scenes_per_s": float(m.group(1)), "workers": int(m.group(2)),
                          "wall_s_including_startup": wall}
    print(f"\nbera data generate: {out.strip()}")
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
