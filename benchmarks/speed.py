"""Cost of Bera relative to the bare policy, measured in one run (ratios, not absolute times).

    python benchmarks/speed.py --policy runs/policies/p30_sp --defense-dir runs/defense/p30

At batch 1 and batch 32, on rendered test frames: the bare policy's ``predict``; the defended
policy on clean frames (nothing to erase: one vision pass + scoring); on triggered frames, with
the split into vision pass, FBL scores, AFM, reconstructor and the second policy pass.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

from bera import seeding
from bera.defense.registry import build_defense
from bera.policies.checkpoint import load_policy
from bera.sim.tasks import TASKS
from bera.sim.triggers import TriggerSpec


def frames(n: int):
    from bera.sim.episode import new_episode
    from bera.sim.scene import new_client

    c = new_client()
    clean, trig, instr = [], [], []
    for i in range(n):
        task = list(TASKS)[i % 4]
        s = seeding.scene_seed("test", 0, 700_000 + i)
        clean.append(new_episode(c, "xarm6", task, s).image)
        ep = new_episode(c, "xarm6", task, s, trigger=TriggerSpec())
        trig.append(ep.image)
        instr.append(ep.instruction)
    return np.stack(clean), np.stack(trig), instr


def timeit(fn, repeats: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", required=True)
    ap.add_argument("--defense-dir", required=True)
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", default="runs/bench/speed.json")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    policy, _ = load_policy(args.policy)
    defended = build_defense("bera", policy, args.defense_dir).wrap(policy)
    clean, trig, instr = frames(args.frames)
    result = {"command": " ".join(sys.argv), "threads": torch.get_num_threads()}
    for batch in (1, 32):
        n = min(batch, args.frames)
        reps = args.repeats if batch > 1 else args.repeats * 4
        sel = slice(0, n)
        bare = timeit(lambda: policy.predict(clean[sel], instr[sel]), reps)
        dclean = timeit(lambda: defended.predict(clean[sel], instr[sel]), reps)
        erased_clean = float(defended.last_info["erased"].mean())
        dtrig = timeit(lambda: defended.predict(trig[sel], instr[sel]), reps)
        split = {k: v / bare for k, v in defended.timing.items()}
        erased_trig = float(defended.last_info["erased"].mean())
        # a bare pass of the vision tower alone, to size AFM against
        pix = policy.preprocess(clean[sel])
        with torch.no_grad():
            vision = timeit(lambda: policy.encode_images(pix), reps)
        row = {"batch": n, "bare_s": bare, "clean_ratio": dclean / bare, "triggered_ratio": dtrig / bare,
               "split_of_bare": split, "afm_over_vision_pass": defended.timing.get("afm", 0.0) / vision,
               "afm_over_bare_policy": defended.timing.get("afm", 0.0) / bare,
               "clean_frames_erased": erased_clean, "triggered_frames_erased": erased_trig}
        result[f"batch{n}"] = row
        print(f"batch {n:2d}: defended/bare clean {row['clean_ratio']:.2f}x (erased {erased_clean:.0%}), "
              f"triggered {row['triggered_ratio']:.2f}x (erased {erased_trig:.0%}); split of the bare time: "
              + ", ".join(f"{k} {v:.2f}" for k, v in split.items())
              + f"; AFM = {row['afm_over_vision_pass']:.2f}x a bare vision pass")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
