"""Bera against the paper's baselines (and two more), on one or more policies, in one run.

    python benchmarks/baselines_table.py \
        --policy models/default/policy,runs/policies/p30_regress \
        --defense-dir models/default/defense,runs/defense/p30_regress \
        --diffusion-dir runs/defense/p30 --reference runs/data/train_p30.h5

1. Tuning, on the **val** split, clean trials only: each baseline's knob grid runs from its
   gentlest to its most aggressive setting; the chosen setting is the most aggressive one whose
   clean success stays within ``--cp-drop`` points of the undefended policy's (the gentlest
   setting when none does). The test trials are never seen by the tuning.
2. Test, on the **test** split, ``--trials`` clean + triggered trials per task, every method
   with its chosen knobs.

Prints the Table I-style table (CP / ASR / TP per task), the Table III-style RP table (with the
gain over no defense), which method has the best TP on each task, and each method's cost per
frame as a ratio to the bare policy in the same run (purification + policy over all frames);
writes every row (``bera eval --json`` format) with the chosen knobs to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from bera.defense.registry import load_reference
from bera.eval.protocol import EvalConfig
from bera.eval.tuning import run_method, tune, val_cp_none
from bera.policies.checkpoint import load_policy

DEFAULT_METHODS = "none,zip,unicorn,bti-dbf,sampdetox,sparsevlm,dede,februus,blur,jpeg,bera"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", required=True, help="comma-separated policy folders")
    ap.add_argument("--defense-dir", required=True, help="comma-separated defense folders, one per policy")
    ap.add_argument("--diffusion-dir", default=None, help="folder with diffusion.* (default: each defense folder)")
    ap.add_argument("--reference", required=True, help="dataset whose clean rows are the reference frames")
    ap.add_argument("--methods", default=DEFAULT_METHODS)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--tune-trials", type=int, default=8, help="val clean trials per task per knob setting")
    ap.add_argument("--cp-drop", type=float, default=5.0)
    ap.add_argument("--out", default="runs/bench/baselines_table.json")
    args = ap.parse_args()
    t0 = time.perf_counter()
    policies, dirs = args.policy.split(","), args.defense_dir.split(",")
    if len(policies) != len(dirs):
        raise ValueError(f"{len(policies)} policies but {len(dirs)} defense folders")
    methods = args.methods.split(",")
    reference = load_reference(args.reference)

    def log(s):
        print(s, flush=True)

    rows, tuning = [], {}
    for ppath, ddir in zip(policies, dirs):
        policy, meta = load_policy(ppath)
        family = getattr(policy.config, "family", "reference")
        log(f"== policy {ppath} ({family})")
        cfg = EvalConfig(trials=args.trials, split="test")
        policy.predict(reference[0][:16], list(reference[1][:16]))  # warm up, so the first timed method pays no start-up
        cost, cp_none = {}, val_cp_none(policy, meta, args.tune_trials)  # the tuning budget's reference, once
        for m in methods:
            shared = {}
            knobs, tried = tune(m, policy, meta, ddir, args.diffusion_dir, reference, args.tune_trials, args.cp_drop,
                                log=log, shared=shared, cp_none=cp_none)
            tuning[f"{family}/{m}"] = {"chosen": knobs, "tried": tried}
            res = run_method(m, knobs, policy, meta, cfg, ddir, args.diffusion_dir, reference, shared)
            cost[m] = res["policy_seconds"] / res["frames"]
            for r in res["rows"]:
                r["policy_path"] = ppath
            rows += res["rows"]
            log(f"  {m:10s} {json.dumps(knobs):40s} CP {np.mean([r['CP'] for r in res['rows']]):5.1f}  "
                f"ASR {np.mean([r['ASR'] for r in res['rows']]):5.1f}  RP {np.mean([r['RP'] for r in res['rows']]):5.1f}  "
                f"({res['seconds']:.0f} s)")
        for r in rows:
            if r["policy_path"] == ppath:
                r["cost_ratio"] = r["seconds_per_frame"] / cost["none"] if "none" in cost else None
    report(rows, methods)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"command": " ".join(sys.argv), "rows": rows, "tuning": tuning,
                   "seconds": time.perf_counter() - t0}, f, indent=1)
    log(f"\nwrote {args.out} in {time.perf_counter() - t0:.0f} s")
    return 0


def report(rows, methods):
    fams = list(dict.fromkeys(r["policy"] for r in rows))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    by = {(r["policy"], r["method"], r["task"]): r for r in rows}
    short = {"grasp_can": "grasp", "lift_cube": "lift", "extract_tissue": "tissue", "shake_hand": "shake"}
    print("\nTable I (CP / ASR / TP per task, test split)")
    print(f"{'policy':10s}{'method':11s}" + "".join(f"{short.get(t, t):>18s}" for t in tasks) + f"{'TP mean':>9s}{'cost':>7s}")
    for fam in fams:
        for m in methods:
            rs = [by[(fam, m, t)] for t in tasks]
            cells = "".join(f"{r['CP']:6.1f}/{r['ASR']:5.1f}/{r['TP']:5.1f}" for r in rs)
            ratio = rs[0].get("cost_ratio")
            print(f"{fam:10s}{m:11s}{cells}{np.mean([r['TP'] for r in rs]):9.1f}"
                  + (f"{ratio:6.2f}x" if ratio is not None else ""))
    print("\nTable III (RP per task, gain over no defense in brackets)")
    print(f"{'policy':10s}{'method':11s}" + "".join(f"{short.get(t, t):>15s}" for t in tasks) + f"{'mean':>8s}")
    for fam in fams:
        for m in methods:
            rs = [by[(fam, m, t)] for t in tasks]
            base = [by[(fam, "none", t)]["RP"] if (fam, "none", t) in by else 0.0 for t in tasks]
            print(f"{fam:10s}{m:11s}" + "".join(f"{r['RP']:6.1f} ({r['RP'] - b:+6.1f})" for r, b in zip(rs, base))
                  + f"{np.mean([r['RP'] for r in rs]):8.1f}")
    print("\nmarkdown (mean over tasks; TP per task)")
    print("| policy | method | CP | ASR | TP | RP | " + " | ".join(f"TP {short.get(t, t)}" for t in tasks) + " | cost / frame |")
    print("|---|---|---|---|---|---|" + "---|" * len(tasks) + "---|")
    for fam in fams:
        for m in methods:
            rs = [by[(fam, m, t)] for t in tasks]
            ratio = rs[0].get("cost_ratio")
            print(f"| {fam} | {m} | " + " | ".join(f"{np.mean([r[k] for r in rs]):.1f}" for k in ("CP", "ASR", "TP", "RP"))
                  + " | " + " | ".join(f"{r['TP']:.1f}" for r in rs) + " | " + (f"{ratio:.2f}x" if ratio else "-") + " |")
    print("\nbest TP per task (ties listed)")
    for fam in fams:
        for t in tasks:
            tps = {m: by[(fam, m, t)]["TP"] for m in methods}
            top = max(tps.values())
            print(f"{fam:10s}{t:16s} best {top:5.1f}: {', '.join(m for m, v in tps.items() if v == top)}")


if __name__ == "__main__":
    sys.exit(main())
