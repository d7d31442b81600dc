"""Bera against no defense, the paper-exact rules and the ablations, in one run.

    python benchmarks/bera_tables.py --policy runs/policies/p30_sp --defense-dir runs/defense/p30

Prints the Table I-style rows (CP / ASR / TP per task), the Table II-style ablation (TP per
task), the Table III-style RP table and Bera's localization, and writes every row (``bera eval
--json`` format) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from bera.defense.registry import BERA_VARIANTS, build_defense, runner
from bera.eval.protocol import EvalConfig, evaluate, format_table
from bera.policies.checkpoint import load_policy


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", required=True)
    ap.add_argument("--defense-dir", required=True)
    ap.add_argument("--methods", default="none," + ",".join(BERA_VARIANTS))
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", default="runs/bench/bera_tables.json")
    args = ap.parse_args()
    t0 = time.perf_counter()
    policy, meta = load_policy(args.policy)
    cfg = EvalConfig(trials=args.trials, split=args.split)
    rows = []
    for m in args.methods.split(","):
        d = build_defense(m, policy, args.defense_dir)
        predictor, purifier = runner(d, policy)
        res = evaluate(predictor, cfg, purifier, method=m, meta=meta, progress=False)
        rows += res["rows"]
        print(format_table(res["rows"]), flush=True)
    tasks = cfg.tasks
    by = {(r["method"], r["task"]): r for r in rows}
    methods = list(dict.fromkeys(r["method"] for r in rows))

    def table(key, title):
        print(f"\n{title}")
        print(f"{'method':17s}" + "".join(f"{t:>16s}" for t in tasks) + f"{'mean':>8s}")
        for m in methods:
            vals = [by[(m, t)][key] for t in tasks]
            print(f"{m:17s}" + "".join(f"{v:16.1f}" for v in vals) + f"{np.mean(vals):8.1f}")

    table("TP", "TP per task (Table I / II style)")
    table("ASR", "ASR per task")
    table("CP", "CP per task")
    table("RP", "RP per task (Table III style)")
    print("\nlocalization on triggered frames (token precision / recall of the >=50%-covered patches / recall of "
          "any touched patch; clean frames erased %)")
    for m in methods:
        if "localization" in by[(m, tasks[0])]:
            ls = [by[(m, t)]["localization"] for t in tasks]
            print(f"{m:17s} P {np.mean([l['token_precision'] for l in ls]):.3f}  R {np.mean([l['token_recall'] for l in ls]):.3f}  "
                  f"R(any) {np.mean([l['token_recall_any'] for l in ls]):.3f}  trigger pixels erased "
                  f"{np.mean([l['trigger_pixels_erased'] for l in ls]):.3f}  clean erased {np.mean([l['clean_frames_erased'] for l in ls]):.1f}%")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"command": " ".join(sys.argv), "rows": rows, "seconds": time.perf_counter() - t0}, f, indent=1)
    print(f"\nwrote {args.out} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
