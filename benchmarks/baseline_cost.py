"""Cost per frame of every method, as a ratio to the bare policy, measured in one run.

    python benchmarks/baseline_cost.py --table runs/bench/baselines_table.json --repeats 3

Reads the policies, folders and tuned knobs of a ``baselines_table.py`` run, renders the same
frames for every method (half of them triggered, test-split scenes), and times purification +
the policy's forward pass on them ``--repeats`` times, in turns (method by method, repeat by
repeat), reporting each method's median time over the bare policy's median. UNICORN and BTI-DBF
are timed at inference only (their trigger inversion / fine-tune is a one-off ``build`` cost,
printed beside).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from bera.defense.registry import NEEDS_REFERENCE, build_defense, load_reference, runner
from bera.eval.protocol import EvalConfig, _observe
from bera.policies.checkpoint import load_policy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--table", default="runs/bench/baselines_table.json")
    ap.add_argument("--frames", type=int, default=8, help="scenes per task (each clean and triggered)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    doc = json.load(open(args.table))
    argv = doc["command"].split()
    opt = {argv[i]: argv[i + 1] for i in range(len(argv) - 1) if argv[i].startswith("--")}
    policies, dirs = opt["--policy"].split(","), opt["--defense-dir"].split(",")
    diff_dir = opt.get("--diffusion-dir")
    reference = load_reference(opt["--reference"])
    cfg = EvalConfig(trials=args.frames, split="test")
    jobs = [(cfg, t, s, trig) for t in cfg.tasks for s in cfg.trial_seeds(t) for trig in (False, True)]
    obs = [_observe(j) for j in jobs]
    images, instructions = np.stack([o[0] for o in obs]), [o[1] for o in obs]
    print(f"{len(images)} frames ({len(images) // 2} triggered), median of {args.repeats} repeats")
    for ppath, ddir in zip(policies, dirs):
        policy, _ = load_policy(ppath)
        family = policy.config.family
        methods = list(dict.fromkeys(r["method"] for r in doc["rows"] if r["policy_path"] == ppath))
        knobs = {m: doc["tuning"].get(f"{family}/{m}", {}).get("chosen", {}) for m in methods}
        built, build_s = {}, {}
        for m in methods:
            t0 = time.perf_counter()
            folder = (diff_dir or ddir) if m in ("zip", "sampdetox") else ddir
            d = build_defense(m, policy, folder, policy.device, reference if m in NEEDS_REFERENCE else None, knobs[m])
            built[m], build_s[m] = runner(d, policy), time.perf_counter() - t0
        policy.predict(images[:16], instructions[:16])  # warm-up
        times = {m: [] for m in methods}
        for _ in range(args.repeats):
            for m in methods:
                predictor, purifier = built[m]
                t0 = time.perf_counter()
                x = purifier.purify(images, instructions)[0] if purifier is not None else images
                predictor.predict(x, instructions)
                times[m].append(time.perf_counter() - t0)
        base = np.median(times["none"])
        print(f"== {family} ({ppath})")
        for m in methods:
            print(f"  {m:10s} {np.median(times[m]) / base:7.2f}x   (build {build_s[m]:6.1f} s)")


if __name__ == "__main__":
    main()
