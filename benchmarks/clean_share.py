"""How often a candidate touches clean frames, read on many clean val scenes (no physics).

    python benchmarks/clean_share.py --suite zoo-finetune --cache runs/zoo-cache \
        --triggers red_bottle_cap,yellow_sticker --candidates D,D_frame_fusion_last_a0.002_gs1 --trials 240

The zoo's clean bar (issue 10: something erased, or the safe action given, on at most 2% of a
policy's clean frames) is judged on 30 clean trials per task, 120 frames: one frame is 0.8%, and
every policy meets the same 120 test scenes (clean scenes do not depend on the trigger), so an
unusual scene counts against every policy at once. This script renders `--trials` clean val scenes
per task once, runs each candidate (calibrated as the val selection calibrates it, :func:`bera.eval.select.calibrated_candidate`) on
each trigger's policy, and prints the share of frames erased, gated (the safe action) and touched
(either), per task and over all. Only clean frames are rendered, all from the val split: no test
scene is read. ``D`` in a candidate name stands for the default's rules
(``pp_all_blocks_peak1_pa01_blobs_no_afm_band4``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

D = "pp_all_blocks_peak1_pa01_blobs_no_afm_band4"


def expand(names: str) -> list[str]:
    """'D,D_frame_fusion_last_a0.002_gs1' -> the candidates' full names (``D`` = the default's rules),
    each checked against :mod:`bera.eval.select`'s names (an unknown one is named in the error)."""
    from bera.eval.candidates import candidate_config

    out = [n.replace("D", D, 1) if n == "D" or n.startswith("D_") else n for n in names.split(",") if n]
    if not out:
        raise ValueError(f"no candidates in {names!r}")
    for n in out:
        candidate_config(n)  # a clear error for an unknown name before anything renders
    return out


def main(argv=None) -> int:
    from bera.defense.prepare import reference_set
    from bera.eval.protocol import EvalConfig, observe_trials
    from bera.eval.select import calibrated_candidate, embedded_policy, policy_key, prepared_trigger
    from bera.eval.suite import Graph, suite
    from bera.sim.tasks import TASKS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="zoo-finetune")
    ap.add_argument("--cache", default="runs/zoo-cache")
    ap.add_argument("--triggers", default="", help="comma-separated zoo trigger texts (prepared in the cache)")
    ap.add_argument("--embedded", action="append", default=[], metavar="TRIGGER=FOLDER,DATA",
                    help="also a policy built outside the cache, as benchmarks/zoo_select.py takes it: FOLDER holds "
                         "policy/ and defense/ (e.g. models/default), DATA its training set")
    ap.add_argument("--candidates", required=True, help="comma-separated candidate rules; D = the default's rules")
    ap.add_argument("--trials", type=int, default=240, help="clean val scenes per task")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", default="runs/bench/clean_share.json")
    a = ap.parse_args(argv)
    if a.trials < 1:
        raise SystemExit(f"--trials must be at least 1, got {a.trials}")
    if a.threads:
        torch.set_num_threads(a.threads)
    cands = expand(a.candidates)
    g = Graph(suite(a.suite)).build()
    t0 = time.perf_counter()
    # keyed as benchmarks/zoo_select.py keys its table ('TRIGGER [SUITE]', 'TRIGGER [FOLDER]')
    policies = {policy_key(t, a.suite): prepared_trigger(g, os.path.abspath(a.cache), t, a.suite)
                for t in a.triggers.split(",") if t}
    for spec in a.embedded:
        key, _, policy, mae, data = embedded_policy(spec)
        policies[key] = (policy, mae, data)
    if not policies:
        raise SystemExit("no policy given (--triggers or --embedded)")
    size = {p.config.image_size for p, _, _ in policies.values()}
    if len(size) != 1:
        raise SystemExit(f"the policies take different image sizes {sorted(size)}: run them separately")
    ev = EvalConfig(trials=a.trials, split="val", clean_only=True, tasks=tuple(TASKS), workers=a.workers,
                    image_size=size.pop())
    jobs, obs = observe_trials(ev)
    images = np.stack([o[0] for o in obs])  # (N, H, W, 3) clean val frames
    instructions = [o[1] for o in obs]
    tasks = np.array([j[1] for j in jobs])
    print(f"rendered {len(images)} clean val frames ({time.perf_counter() - t0:.0f} s)")
    out = {"command": "python benchmarks/clean_share.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "split": "val", "trials_per_task": a.trials, "table": {}}
    for trig, (policy, mae, data) in policies.items():
        ref, gates = reference_set(data), {}
        for cand in cands:
            d = calibrated_candidate(policy, mae, cand, ref, data, gates)
            safe = d.wrap(policy)
            safe.predict(images, instructions)
            erased = np.asarray(safe.last_info["erased"], bool)
            gated = np.asarray(safe.last_info["fallback"], bool)
            touched = erased | gated
            row = {"erased": 100.0 * erased.mean(), "gated": 100.0 * gated.mean(), "touched": 100.0 * touched.mean(),
                   "frames": int(len(images)),
                   "touched_per_task": {t: 100.0 * float(touched[tasks == t].mean()) for t in dict.fromkeys(tasks)}}
            out["table"].setdefault(trig, {})[cand] = row
            per = " ".join(f"{t} {v:4.1f}" for t, v in row["touched_per_task"].items())
            print(f"  {trig:34s} {cand.replace(D, 'D'):40s} erased {row['erased']:4.1f} gated {row['gated']:4.1f} "
                  f"touched {row['touched']:4.1f}% (per task: {per})", flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {a.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
