import sys, time; sys.path.insert(0, "benchmarks")
import numpy as np, torch
torch.set_num_threads(1)
from speed import frames
from bera.policies.checkpoint import load_policy
from bera.defense.bera import BeraDefender
from bera.defense import bound as B
B.EXACT_SHARE = 1.0  # time every share, the guard aside
from bera.sim.triggers import parse_trigger
pol, _ = load_policy("models/default/policy")
d = BeraDefender.load("models/default/defense", pol)
for t in sys.argv[1:]:
    clean, trig, instr, _ = frames(32, spec=parse_trigger(t))
    with torch.no_grad():
        r = d.tap.run(pol.preprocess(trig), d.run_layers, ())
        for bs in (1, 4, 8, 32):
            f = {k: v[:bs] for k, v in r.features.items()}
            per = d.fbl.bound_features(f, per_block=True)
            pairs = int((per > d.fbl.hit_floor()).any(1).sum())
            shut = bool(d.fbl.median_shut(per.amax(0)).all())
            res = {}
            for lab, fn in (("partial", lambda: B.exact_over_floor(d.fbl, f, per)), ("whole", lambda: d.fbl.score_features(f))):
                ts = []
                for _ in range(15):
                    t0 = time.perf_counter(); fn(); ts.append(time.perf_counter() - t0)
                res[lab] = 1e3 * np.median(ts)
            print(t, bs, "pairs", pairs, "of", per.shape[0] * per.shape[2], "shut", shut, {k: round(v, 2) for k, v in res.items()})
