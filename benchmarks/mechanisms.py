"""Why ZIP, DeDe and SparseVLM do little here: each explanation measured on Table I's test frames.

    python benchmarks/mechanisms.py --workers 2 --threads 2
    python benchmarks/mechanisms.py --trials 2 --tasks lift_cube --methods dede --first 2 \\
        --out runs/mech-smoke --work runs/mech-smoke/work --borrow ''              # a smoke run

For each family (``--family NAME=FOLDER``, as in benchmarks/frontier.py) and every setting of the
frontier's sweeps of ``--methods`` (:data:`bera.eval.frontier.FRONTIER_GRIDS`): how much of the
trigger survives purification (ZIP, blur, JPEG), how much of it DeDe masks and SparseVLM prunes,
and the physics-executed ASR of the triggered trials split by that coverage
(:mod:`bera.eval.mechanisms`). Executions the frontier already made are reused from ``--borrow``.

Writes ``mechanisms.json`` and ``mechanisms.md`` to ``--out`` (default docs/results/frontier/)
and prints every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

DEFAULT_FAMILIES = ("reference=models/default", "regress=models/regress")


def main(argv=None) -> int:
    from bera.defense.registry import NEEDS_REFERENCE, load_reference
    from bera.eval.bench import _commit
    from bera.eval.frontier import FRONTIER_GRIDS
    from bera.eval.mechanisms import METHODS, markdown, measure
    from bera.eval.protocol import EvalConfig
    from bera.policies.checkpoint import load_policy
    from bera.sim.tasks import TASKS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--family", action="append", default=[], metavar="NAME=FOLDER",
                    help="a policy family and its folder with policy/ and defense/ (repeatable; default: "
                         + ", ".join(DEFAULT_FAMILIES) + ")")
    ap.add_argument("--diffusion-dir", default="models/default/defense", help="folder with diffusion.* for ZIP")
    ap.add_argument("--reference", default="runs/data/train_p30.h5", help="clean reference rows (SparseVLM)")
    ap.add_argument("--methods", default=",".join(METHODS), help="baselines to measure")
    ap.add_argument("--first", type=int, default=0, help="only the first N settings of each sweep (0 = all)")
    ap.add_argument("--trials", type=int, default=30, help="clean (and as many triggered) test trials per task")
    ap.add_argument("--tasks", default="", help="comma-separated tasks (default: all four)")
    ap.add_argument("--workers", type=int, default=0, help="processes executing (0 = one per core)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    ap.add_argument("--work", default="runs/mechanisms/work", help="this measurement's frames and executions")
    ap.add_argument("--borrow", default="runs/frontier/work", help="a frontier work folder to reuse executions from")
    ap.add_argument("--out", default="docs/results/frontier")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    t_start = time.perf_counter()
    methods = tuple(m for m in a.methods.split(",") if m)
    unknown = [m for m in methods if m not in FRONTIER_GRIDS]
    if unknown:
        raise SystemExit(f"no sweep for {unknown}; known: {', '.join(FRONTIER_GRIDS)}")
    grids = {m: FRONTIER_GRIDS[m][:a.first or None] for m in methods}
    tasks = tuple(t for t in a.tasks.split(",") if t) or tuple(TASKS)
    reference = load_reference(a.reference) if any(m in NEEDS_REFERENCE for m in methods) else None
    ev = EvalConfig(trials=a.trials, tasks=tasks, split="test", workers=a.workers)

    def log(s):
        print(s, flush=True)

    records = []
    for spec in a.family or DEFAULT_FAMILIES:
        name, _, folder = spec.partition("=")
        if not (name and folder):
            raise SystemExit(f"--family wants NAME=FOLDER, got {spec!r}")
        policy, meta = load_policy(os.path.join(folder, "policy"))
        log(f"== {name} ({folder}): {', '.join(methods)}, {ev.trials} + {ev.trials} trials x {len(tasks)} tasks")
        records += measure(policy, meta, ev, os.path.join(folder, "defense"), a.diffusion_dir, reference, methods,
                           grids, work=a.work, borrow=a.borrow or None, log=log)
    wall = time.perf_counter() - t_start
    command = " ".join(["python", "benchmarks/mechanisms.py", *(argv if argv is not None else sys.argv[1:])])
    os.makedirs(a.out, exist_ok=True)
    doc = {"records": records, "command": command, "commit": _commit(), "wall_time_s": wall,
           "config": {"trials": ev.trials, "tasks": list(tasks), "split": ev.split, "trigger": ev.trigger,
                      "proportion": ev.proportion, "grids": grids, "threads": torch.get_num_threads()}}
    with open(os.path.join(a.out, "mechanisms.json"), "w") as f:
        json.dump(doc, f, indent=1)
    md = ["# Why ZIP, DeDe and SparseVLM do little here: the mechanisms, measured", "",
          f"Command: `{command}`  ", f"Commit: `{doc['commit']}`  ", f"Wall time: {wall:.0f} s", "",
          f"Test split, {ev.trials} triggered trials per task ({', '.join(tasks)}), trigger {ev.trigger} at "
          f"{ev.proportion:.2f} of the view, each paired with the clean frame of its scene; ASR and RP executed in "
          "physics. *survival*: mean |P(x_t) - P(x_c)| over the trigger's pixels / mean |x_t - x_c| there (1 = the "
          "trigger kept intact); *floor*: the same numerator outside the trigger. *coverage*: share of the "
          "trigger's pixels masked (DeDe) or pruned (SparseVLM), with the share of all pixels in brackets; "
          "the last column splits the triggered trials by coverage. See `bera.eval.mechanisms`.", "",
          *markdown(records)]
    with open(os.path.join(a.out, "mechanisms.md"), "w") as f:
        f.write("\n".join(md) + "\n")
    log(f"wrote {a.out}/mechanisms.json and mechanisms.md ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
