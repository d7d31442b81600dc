"""Where the frame gate's clean abstentions come from: the tower part's and the fusion part's
open rates on the calibration's own reference frames, on other clean training frames (the policy
trained on them; not in the reference), and on fresh val-split renders (the speed bench's scenes).

    python benchmarks/frame_fresh_probe.py --policy models/default/policy --defense-dir DIR \
        --data runs/data/train_p30.h5 --out runs/frame_fresh.json

DIR: a calibration with the fusion's states (``bera calibrate``, this code).
"""
import argparse
import json
import os
import sys
from dataclasses import replace

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(__file__))
from speed import frames  # noqa: E402  (the speed bench's renders)

from bera.data import dataset  # noqa: E402
from bera.defense.bera import BeraDefender  # noqa: E402
from bera.defense.frame import fused_readout  # noqa: E402
from bera.defense.prepare import reference_set  # noqa: E402
from bera.policies.checkpoint import load_policy  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--defense-dir", required=True)
    ap.add_argument("--data", required=True, help="the training data the calibration's reference came from")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    pol, _ = load_policy(a.policy)
    d = BeraDefender.load(a.defense_dir, pol, None)
    d = BeraDefender.load(a.defense_dir, pol, None, replace(d.config, frame_gate=True, frame_fusion=True))
    ref, rinstr = reference_set(a.data)
    data = dataset.load(a.data, fields=("images", "instruction", "poisoned"))
    inref = {x.tobytes() for x in ref}
    other = [i for i in np.flatnonzero(~data["poisoned"]) if data["images"][i].tobytes() not in inref][:a.frames]
    fresh, finstr = frames(a.frames, trigger=False, split="val", offset=0, instructions=True)

    @torch.no_grad()
    def rates(imgs, instr):
        r = d.tap.run(pol.preprocess(imgs), d.frame_layers, ())
        tower = d.frame_ratio(r.features)
        fusion = d.frame_ratio(fused_readout(pol, r.output, list(instr))[1])
        return {"tower_open": float((tower > 1).mean()), "fusion_open": float((fusion > 1).mean()),
                "either_open": float(((tower > 1) | (fusion > 1)).mean()), "n": len(imgs)}

    out = {"command": "python benchmarks/frame_fresh_probe.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "alpha": d.config.frame_alpha, "reference": rates(ref[:a.frames], rinstr[:a.frames]),
           "train_not_reference": rates(data["images"][other], [str(t) for t in data["instruction"][other]]),
           "fresh_val": rates(fresh, finstr)}
    print(json.dumps(out, indent=1))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
