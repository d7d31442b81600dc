import sys; sys.path.insert(0, "benchmarks")
import numpy as np, torch
torch.set_num_threads(1)
from speed import frames
from bera.policies.checkpoint import load_policy
from bera.defense.bera import BeraDefender
from bera.defense import bound as B
B.EXACT_SHARE = 1.0  # every pair, the guard aside: the upper medians
pol, _ = load_policy("models/default/policy")
d = BeraDefender.load("models/default/defense", pol)
f0 = d.fbl
print("token_tau", f0.token_tau, "frame_tau", f0.frame_tau, "peak_tau", f0.peak_tau, "ratio", f0.config.ratio)
clean, trig, instr, masks = frames(8)
with torch.no_grad():
    r = d.tap.run(pol.preprocess(trig), d.run_layers, ())
    per = d.fbl.bound_features(r.features, per_block=True)
    up = B.exact_over_floor(d.fbl, r.features, per)
    s = d.fbl.score_features(r.features)
    for i in range(8):
        print(i, "med exact %.3f upper %.3f  bound-med %.3f  over %d max %.2f" % (s[i].median(), up[i].median(), per.amax(0)[i].median(), (s[i] > f0.token_tau).sum(), s[i].max()))
    print("per-block bound over floor count per block:", (per > f0.token_tau).sum((1,2)).tolist())
    print("exact per block over floor:", [( (d.fbl.score(r.features[0])/d.fbl.scale) > f0.token_tau).sum().item()] + [((p.score(r.features[l])/p.token_tau) > f0.token_tau).sum().item() for l,p in d.fbl.parts.items()])
