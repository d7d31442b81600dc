"""Where a clean frame's cost goes at batch 1 on the embedded default: each piece of the defended call timed
alone, paired and rotated with the bare call as benchmarks/speed.py times them (300 repeats, frames walked).

    python docs/results/zoo/session31/clean_cost_probe.py      # -> clean_cost_probe.txt

``tap``: the tapped tower pass (FBL's blocks kept); ``localize``: FBL's clean test on the bound, on a stored pass;
``head``: the action head on a stored pass; ``def``: the whole defended call. Timing only.
"""
import sys, numpy as np, torch
sys.path.insert(0, "benchmarks")
torch.set_num_threads(1)
torch.set_grad_enabled(False)
from speed import frames, timed_wrap, paired, batch_sel
from bera.defense.registry import build_defense
from bera.policies.checkpoint import load_policy
policy, _ = load_policy("models/default/policy")
d = timed_wrap(build_defense("bera", policy, "models/default/defense"), policy)
D = d.defender
clean, trig, instr, _ = frames(24)
sel = batch_sel(len(clean), 1)
res = {}
for i in range(24):
    s = slice(i, i+1)
    res[i] = D.tap.run(policy.preprocess(clean[s]), D.run_layers, D.afm.layers)
calls = {
 "bare": lambda r: policy.predict(clean[sel(r)], instr[sel(r)]),
 "def": lambda r: d.predict(clean[sel(r)], instr[sel(r)]),
 "encode": lambda r: policy.encode_images(policy.preprocess(clean[sel(r)])),
 "tap": lambda r: D.tap.run(policy.preprocess(clean[sel(r)]), D.run_layers, D.afm.layers),
 "tap_final": lambda r: D.tap.run(policy.preprocess(clean[sel(r)]), (), ()),
 "localize": lambda r: D.localize(res[r % 24], None, deferred=True),
 "head": lambda r: d._head(res[r % 24].output, instr[sel(r)]),
}
out = paired(calls, 300)
t = {k: np.array(v) for k, v in out["times"].items()}
for k in t:
    print(f"{k:10s} {np.median(t[k])*1e3:.3f} ms   /bare {np.median(t[k]/t['bare']):.3f}")
