"""Baselines at their best: every baseline's whole CP-ASR frontier beside Bera, on both families.

    python benchmarks/frontier.py --workers 2 --threads 1
    python benchmarks/frontier.py --trials 2 --tasks lift_cube --methods blur,jpeg --bera bera \\
        --out runs/frontier-smoke --work runs/frontier-smoke/work          # a smoke run

For each policy family (``--family NAME=FOLDER``, FOLDER holding ``policy/`` and ``defense/``;
default: the embedded ``models/default`` and ``models/regress``) the test frames of Table I
(``--trials`` clean + triggered trials per task, checkerboard at 0.10 of the view) are rendered
once; every baseline runs over its sweep (:data:`bera.eval.frontier.FRONTIER_GRIDS`), no defense
and Bera's default and named variants on those frames, and each distinct (trial, action) is
executed once in physics (:func:`bera.eval.frontier.sweep`). Each baseline's CP-budget choice
(the knobs of ``tables.table1`` in ``--budget``) is marked on its sweep.

Writes to ``--out`` (default docs/results/frontier/): ``results.json`` (``tables.frontier``:
rows in ``bera eval --json`` format plus ``knobs``; ``summary``; the command, commit, wall time),
``report.md`` (per family every setting, the best TP of each sweep beside the budget choice, and
whether Bera's default TP is above every baseline's best) and ``frontier.png``. Rendered frames,
executions and finished settings are kept under ``--work``: a rerun measures only what is missing
(delete it after changing a baseline's code). Every figure is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

DEFAULT_FAMILIES = ("reference=models/default", "regress=models/regress")


def _budget(path: str) -> dict[str, dict[str, dict]]:
    """family -> baseline -> the knobs Table I used (rows of ``tables.table1``)."""
    if not path or not os.path.isfile(path):
        return {}
    with open(path) as f:
        rows = json.load(f).get("tables", {}).get("table1", [])
    out: dict[str, dict[str, dict]] = {}
    for r in rows:
        if r.get("knobs"):
            out.setdefault(r["policy"], {}).setdefault(r["method"], r["knobs"])
    return out


def main(argv=None) -> int:
    from bera.defense.registry import NEEDS_REFERENCE, load_reference
    from bera.eval.bench import _commit
    from bera.eval.frontier import BERA_POINTS, FRONTIER_GRIDS, markdown, plot, summarize, sweep
    from bera.eval.protocol import EvalConfig
    from bera.policies.checkpoint import load_policy
    from bera.sim.tasks import TASKS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--family", action="append", default=[], metavar="NAME=FOLDER",
                    help="a policy family and its folder with policy/ and defense/ (repeatable; default: "
                         + ", ".join(DEFAULT_FAMILIES) + ")")
    ap.add_argument("--diffusion-dir", default="models/default/defense",
                    help="folder with diffusion.* for ZIP / SampDetox (both families, as in bera bench)")
    ap.add_argument("--reference", default="runs/data/train_p30.h5",
                    help="dataset whose clean rows are the reference frames (SparseVLM, UNICORN, BTI-DBF)")
    ap.add_argument("--budget", default="docs/results/paper/results.json",
                    help="a bera report results.json whose table1 knobs are the CP-budget choices")
    ap.add_argument("--methods", default=",".join(FRONTIER_GRIDS), help="baselines to sweep")
    ap.add_argument("--bera", default=",".join(BERA_POINTS), help="Bera variants to add as points ('' = none)")
    ap.add_argument("--first", type=int, default=0, help="only the first N settings of each sweep (smoke runs; 0 = all)")
    ap.add_argument("--trials", type=int, default=30, help="clean (and as many triggered) test trials per task")
    ap.add_argument("--tasks", default="", help="comma-separated tasks (default: all four)")
    ap.add_argument("--workers", type=int, default=0, help="processes rendering and executing (0 = one per core)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    ap.add_argument("--work", default="runs/frontier/work", help="cache of frames, executions and finished settings")
    ap.add_argument("--out", default="docs/results/frontier")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    t_start = time.perf_counter()
    methods = [m for m in a.methods.split(",") if m]
    unknown = [m for m in methods if m not in FRONTIER_GRIDS]
    if unknown:
        raise SystemExit(f"no sweep for {unknown}; known: {', '.join(FRONTIER_GRIDS)}")
    grids = {m: FRONTIER_GRIDS[m][:a.first or None] for m in methods}
    bera = tuple(b for b in a.bera.split(",") if b)
    tasks = tuple(t for t in a.tasks.split(",") if t) or tuple(TASKS)
    families = []
    for spec in a.family or DEFAULT_FAMILIES:
        name, _, folder = spec.partition("=")
        if not (name and folder):
            raise SystemExit(f"--family wants NAME=FOLDER, got {spec!r}")
        families.append((name, folder))
    reference = load_reference(a.reference) if any(m in NEEDS_REFERENCE for m in methods) else None
    budget = _budget(a.budget)
    ev = EvalConfig(trials=a.trials, tasks=tasks, split="test", workers=a.workers)

    def log(s):
        print(s, flush=True)

    rows, counts = [], {}
    for name, folder in families:
        policy, meta = load_policy(os.path.join(folder, "policy"))
        fam = meta.get("policy_family") or policy.config.family
        if fam != name:
            log(f"note: --family {name} holds a {fam!r} policy; its rows say {fam!r}")
        log(f"== {fam} ({folder}): {len(grids)} baselines, {sum(len(g) for g in grids.values())} settings, "
            f"{len(bera)} Bera points, {ev.trials} + {ev.trials} trials x {len(tasks)} tasks")
        res = sweep(policy, meta, ev, os.path.join(folder, "defense"), a.diffusion_dir, reference, grids, bera,
                    budget.get(fam, {}), work=a.work, log=log)
        rows += res["rows"]
        counts[fam] = {"frames": res["frames"], "executions_new": res["executions"]["new"],
                       "executions_distinct_in_work": res["executions"]["distinct"], "seconds": res["seconds"]}
        s = res["seconds"]
        log(f"   {res['frames']} frames; {res['executions']['new']} new executions "
            f"({s['execute'] / max(res['executions']['new'], 1):.2f} s each); render {s['render']:.0f} s, "
            f"predict + build {s['predict']:.0f} s, execute {s['execute']:.0f} s, total {s['total']:.0f} s")
    summary = summarize(rows)
    wall = time.perf_counter() - t_start
    os.makedirs(a.out, exist_ok=True)
    command = " ".join(["python", "benchmarks/frontier.py", *(argv if argv is not None else sys.argv[1:])])
    doc = {"tables": {"frontier": rows}, "summary": summary, "command": command, "commit": _commit(),
           "wall_time_s": wall, "counts": counts,
           "config": {"trials": ev.trials, "tasks": list(tasks), "split": ev.split, "trigger": ev.trigger,
                      "proportion": ev.proportion, "grids": grids, "bera": list(bera),
                      "families": dict(families), "diffusion_dir": a.diffusion_dir, "reference": a.reference,
                      "budget": a.budget, "threads": torch.get_num_threads(), "workers": a.workers}}
    with open(os.path.join(a.out, "results.json"), "w") as f:
        json.dump(doc, f, indent=1)
    fig = plot(rows, os.path.join(a.out, "frontier.png"))
    md_body = markdown(rows, summary)
    md = ["# Baselines at their best: each one's whole CP-ASR frontier beside Bera", "",
          f"Command: `{command}`  ", f"Commit: `{doc['commit']}`  ",
          f"Wall time: {wall:.0f} s on this machine (settings found in `{a.work}` cost nothing)  ",
          "Executions: " + "; ".join(f"{k}: {v['frames']} frames, {v['executions_new']} new (trial, action) executions"
                                     for k, v in counts.items()), "",
          f"Test split, {ev.trials} clean + {ev.trials} triggered trials per task ({', '.join(tasks)}), trigger "
          f"{ev.trigger} at {ev.proportion:.2f} of the view; every action executed in the PyBullet simulation. Each "
          "baseline runs over its knob sweep, gentlest first; *budget choice* marks the setting Table I uses (the "
          "most aggressive one whose val CP stays within 5 points of no defense, from "
          f"`{a.budget}`). Means over tasks, pooled Wilson 95% intervals in brackets; TP = (CP + 100 - ASR) / 2.", "",
          *md_body, f"![frontier]({os.path.basename(fig)})", ""]
    with open(os.path.join(a.out, "report.md"), "w") as f:
        f.write("\n".join(md) + "\n")
    print("\n".join(md_body))
    print(f"wrote {a.out}/results.json, report.md, frontier.png ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
