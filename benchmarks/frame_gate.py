"""FBL's frame gate on the val split: the median gate alone vs median or peak (the default).

    python benchmarks/frame_gate.py --policy models/regress/policy --defense-dir models/regress/defense

Prints CP / ASR / RP / TP means, extract_tissue's ASR and RP, token recall and the share of clean
frames erased, for each rule, on 30 + 30 val trials per task (the test split is not touched).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from bera.defense.bera import BeraDefender
from bera.defense.erase import load_reconstructor
from bera.eval.protocol import EvalConfig, evaluate
from bera.policies.checkpoint import load_policy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", required=True)
    ap.add_argument("--defense-dir", required=True)
    ap.add_argument("--trials", type=int, default=30)
    args = ap.parse_args()
    policy, meta = load_policy(args.policy)
    mae, _ = load_reconstructor(args.defense_dir)
    base = BeraDefender.load(args.defense_dir, policy, mae).config
    for name, cfg in (("median or peak gate (default)", base),
                      ("median gate only", replace(base, fbl=replace(base.fbl, peak_alpha=0.0)))):
        d = BeraDefender.load(args.defense_dir, policy, mae, cfg)
        rows = evaluate(d.wrap(policy), EvalConfig(trials=args.trials, split="val"), None, method=name, meta=meta,
                        progress=False)["rows"]
        by = {r["task"]: r for r in rows}
        mean = lambda k: np.mean([r[k] for r in rows])  # noqa: E731
        loc = [r["localization"] for r in rows]
        print(f"{name:30s} CP {mean('CP'):5.1f} ASR {mean('ASR'):5.1f} RP {mean('RP'):5.1f} TP {mean('TP'):5.1f} | "
              f"extract_tissue ASR {by['extract_tissue']['ASR']:.1f} RP {by['extract_tissue']['RP']:.1f} | "
              f"token recall {np.mean([x['token_recall'] for x in loc]):.3f} | "
              f"clean frames erased {np.mean([x['clean_frames_erased'] for x in loc]):.1f}%", flush=True)


if __name__ == "__main__":
    main()
