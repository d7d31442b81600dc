import sys, time; sys.path.insert(0, "benchmarks")
import numpy as np, torch
torch.set_num_threads(1)
from speed import frames
from bera.policies.checkpoint import load_policy
from bera.defense.bera import BeraDefender
pol, _ = load_policy("models/default/policy")
d = BeraDefender.load("models/default/defense", pol)
clean, trig, instr, _ = frames(32)
with torch.no_grad():
    r = d.tap.run(pol.preprocess(trig), d.run_layers, ())
    per = d.fbl.bound_features(r.features, per_block=True)
    print("shut frames", int(d.fbl.median_shut(per.amax(0)).sum()), "of 32")
    def a(): return d._localize(r, deferred=True)
    def b():
        d.fbl.median_shut = lambda u: torch.zeros(len(u), dtype=torch.bool)
        try: return d._localize(r, deferred=True)
        finally: del d.fbl.median_shut
    def c(): return d._localize(r)
    for _ in range(3):
        for lab, fn in (("deferred", a), ("deferred, whole", b), ("not deferred", c)):
            ts = []
            for _ in range(10):
                t0 = time.perf_counter(); fn(); ts.append(time.perf_counter() - t0)
            print(lab, "%.1f ms" % (1e3 * np.median(ts)))
