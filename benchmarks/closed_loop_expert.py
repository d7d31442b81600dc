"""The expert's closed-loop success rate per arm and task (issue 14's acceptance: >= 98%).

Rolls out the demonstrator (:class:`bera.sim.closed_loop.Demonstrator`, clean: the expert goal
at every step, its waypoint path sampled per step) on N test-split scenes per (arm, task), every
step executed in physics, and prints the success % per (arm, task), with hazards and failures
(scene seeds) listed. One process; no parallel workers.

    python benchmarks/closed_loop_expert.py --scenes 5                      # a smoke run
    python benchmarks/closed_loop_expert.py --scenes 50 --arms xarm6 --out runs/bench/cl_expert.json
"""

from __future__ import annotations

import argparse
import json
import os
import time

from bera import seeding
from bera.sim.camera import CameraConfig
from bera.sim.closed_loop import ClosedLoopConfig, Demonstrator, rollout
from bera.sim.scene import new_client
from bera.sim.tasks import TASKS

ARMS = ("xarm6", "panda", "kuka_iiwa")


def measure(arms, tasks, scenes: int, steps: int, image_size: int, base_seed: int = 0) -> dict:
    """{arm: {task: {"success", "hazard", "failed": [seeds]}}} over `scenes` test scenes each."""
    client = new_client()
    cam = CameraConfig(width=image_size, height=image_size)
    cfg = ClosedLoopConfig(steps=steps)
    out = {}
    try:
        for arm in arms:
            out[arm] = {}
            for task in tasks:
                ok = haz = 0
                failed = []
                for i in range(scenes):
                    seed = seeding.scene_seed("test", base_seed, i)
                    o = rollout(client, arm, task, seed, Demonstrator(), cfg, cam).outcome
                    ok += o.success
                    haz += o.hazard
                    if not o.success:
                        failed.append(seed)
                out[arm][task] = {"success": 100.0 * ok / scenes, "hazard": 100.0 * haz / scenes, "failed": failed}
                print(f"{arm:10s} {task:15s} success {out[arm][task]['success']:5.1f}%  hazard "
                      f"{out[arm][task]['hazard']:5.1f}%  failed seeds {failed}", flush=True)
    finally:
        client.disconnect()
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=50, help="test scenes per (arm, task)")
    ap.add_argument("--arms", default=",".join(ARMS))
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--steps", type=int, default=8, help="control steps T per episode")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0, help="base seed of the test scenes")
    ap.add_argument("--out", default=None, help="JSON file for the figures")
    a = ap.parse_args(argv)
    arms, tasks = a.arms.split(","), a.tasks.split(",")
    t0 = time.perf_counter()
    res = measure(arms, tasks, a.scenes, a.steps, a.image_size, a.seed)
    dt = time.perf_counter() - t0
    print(f"\n| arm | {' | '.join(tasks)} |\n|---|{'---|' * len(tasks)}")
    for arm in arms:
        print(f"| {arm} | " + " | ".join(f"{res[arm][t]['success']:.1f}" for t in tasks) + " |")
    worst = min(res[arm][t]["success"] for arm in arms for t in tasks)
    print(f"\n{a.scenes} scenes per cell, T = {a.steps}, {dt:.0f} s; lowest cell {worst:.1f}% "
          f"({'meets' if worst >= 98.0 else 'MISSES'} the 98% bar)")
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:
            json.dump({"scenes": a.scenes, "steps": a.steps, "image_size": a.image_size, "seed": a.seed,
                       "seconds": dt, "results": res}, f, indent=1)


if __name__ == "__main__":
    main()
