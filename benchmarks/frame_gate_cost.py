"""What the frame gate adds to a clean frame: the bare policy, the default, the tower gate and the
tower-and-fusion gate, timed interleaved in one process (A B C D, order rotated each repeat), as
paired ratios to the bare call (median and p25-p75).

    python benchmarks/frame_gate_cost.py --policy models/default/policy --defense-dir DIR \
        --data runs/data/train_p30.h5 --repeats 60 --out runs/frame_gate_cost.json

DIR: a calibration with the fusion's states (``bera calibrate``, this code), its reconstructor beside it.
Clean frames only: on them nothing is erased, so this is the gate's own cost.
"""
import argparse
import json
import platform
import sys
import time
from dataclasses import replace

import numpy as np
import torch

from bera.defense.bera import BeraDefender
from bera.defense.erase import load_reconstructor
from bera.defense.prepare import reference_set
from bera.policies.checkpoint import load_policy


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--defense-dir", required=True)
    ap.add_argument("--data", required=True, help="clean frames to time (their last rows, not the reference's)")
    ap.add_argument("--batches", default="1,32")
    ap.add_argument("--repeats", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    pol, _ = load_policy(a.policy)
    mae, _ = load_reconstructor(a.defense_dir)
    base = BeraDefender.load(a.defense_dir, pol, mae)
    cfgs = {"default": base.config, "tower gate": replace(base.config, frame_gate=True),
            "tower and fusion gate": replace(base.config, frame_gate=True, frame_fusion=True)}
    wrapped = {k: BeraDefender.load(a.defense_dir, pol, mae, c).wrap(pol, on_error="raise") for k, c in cfgs.items()}
    ref, instr = reference_set(a.data, share=1.0)
    out = {"command": "python benchmarks/frame_gate_cost.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "machine": {"cpu": platform.processor() or platform.machine(), "torch_threads": torch.get_num_threads()},
           "design": "interleaved: bare and each defended wrapper once per repeat, order rotated; ratios per repeat"}
    for b in (int(x) for x in a.batches.split(",")):
        imgs, ins = ref[-b:], instr[-b:]
        calls = {"bare": lambda: pol.predict(imgs, ins), **{k: (lambda w=w: w.predict(imgs, ins)) for k, w in wrapped.items()}}
        names = list(calls)
        for f in calls.values():  # warm up
            f()
        times = {k: [] for k in names}
        for r in range(a.repeats):
            for k in names[r % len(names):] + names[:r % len(names)]:
                t0 = time.perf_counter()
                with torch.no_grad():
                    calls[k]()
                times[k].append(time.perf_counter() - t0)
        gated = {k: float(np.asarray(w.last_info["fallback"]).mean()) for k, w in wrapped.items()}
        bare = np.array(times["bare"])
        row = {}
        for k in names[1:]:
            ratio = np.array(times[k]) / bare
            row[k] = {"median": float(np.median(ratio)), "p25": float(np.percentile(ratio, 25)),
                      "p75": float(np.percentile(ratio, 75)), "frames_gated": gated[k]}
            print(f"batch {b:3d} {k:24s} {row[k]['median']:.3f}x [{row[k]['p25']:.3f}-{row[k]['p75']:.3f}] "
                  f"(gated {gated[k]:.0%})", flush=True)
        out[f"batch{b}"] = row
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
