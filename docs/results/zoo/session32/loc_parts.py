"""Where a triggered frame's localization goes at batch 1 on the embedded default: speed.py's 16 triggered test
frames (the 10% checkerboard), 200 calls of each piece, medians in ms; then, per frame, whether the masks are decided
from the scores over the token floor (the upper median against the ratio level).

    python docs/results/zoo/session32/loc_parts.py     # -> loc_parts.txt
"""
import sys, time, numpy as np, torch
sys.path.insert(0, "benchmarks")
torch.set_num_threads(1); torch.set_grad_enabled(False)
from speed import frames
from bera.defense.registry import build_defense
from bera.defense import bound as B
from bera.policies.checkpoint import load_policy
policy, _ = load_policy("models/default/policy")
d = build_defense("bera", policy, "models/default/defense")
D = d
clean, trig, instr, _ = frames(16)
f = D.fbl
rs = [D.tap.run(policy.preprocess(trig[i:i+1]), D.run_layers, D.afm.layers) for i in range(16)]
def t(fn, n=200):
    ts=[]
    for i in range(n):
        r = rs[i % 16]; a=time.perf_counter(); fn(r); ts.append(time.perf_counter()-a)
    return np.median(ts)*1e3
per = {i: f.bound_features(rs[i].features, per_block=True) for i in range(16)}
print("bound      %.3f" % t(lambda r: f.bound_features(r.features, per_block=True)))
print("exact_over %.3f" % t(lambda r: B.exact_over_floor(f, r.features, per[rs.index(r)])))
up = {i: B.exact_over_floor(f, rs[i].features, per[i]) for i in range(16)}
print("none?", sum(u is None for u in up.values()))
print("anom_over  %.3f" % t(lambda r: f.anomalies_over_floor(up[rs.index(r)])))
print("decided", sum(f.anomalies_over_floor(u) is not None for u in up.values()))
print("full score %.3f" % t(lambda r: f.score_features(r.features)))
print("localize   %.3f" % t(lambda r: D.localize(r, None, deferred=True)))
print("one block score 12 pos %.3f" % t(lambda r: f.score(r.features[f.config.layer], torch.arange(12))))
for i in range(16):
    u = up[i]; med = u.median(dim=1).values
    over = (u > f.token_tau).sum(1)
    print(i, "decided", f.anomalies_over_floor(u) is not None, "umed %.3f lvl %.3f" % (med.item(), f.token_tau / f.config.ratio), "over", over.item(), "need share %.2f" % ((per[i] > f.hit_floor()).any(1).float().mean()))
