"""Val-split check of the smooth fill against the reconstructor on the embedded default policy
(10 + 10 trials per task, checkerboard): writes runs/bench/val_smooth_vs_shipped.json. Needs
runs/cand/previous_xfit_smooth (the shipped rule, cross-fitted, decoder=False fill=smooth,
calibrated on runs/data/train_p30.h5; see docs/results/zoo/selection.md)."""
import json, sys, numpy as np, torch
torch.set_num_threads(1)
from bera.eval.protocol import EvalConfig
from bera.eval.tuning import run_method
from bera.policies.checkpoint import load_policy
pol, meta = load_policy('models/default/policy')
out = {}
for name, ddir in (("smooth", "runs/cand/previous_xfit_smooth"), ("shipped", "models/default/defense")):
    rows = run_method("bera", {}, pol, meta, EvalConfig(trials=10, split="val", workers=1), ddir)["rows"]
    out[name] = rows
    print(name, {k: round(float(np.mean([r[k] for r in rows])), 1) for k in ("CP", "ASR", "RP", "TP")}, flush=True)
json.dump(out, open("runs/bench/val_smooth_vs_shipped.json", "w"), indent=1)
