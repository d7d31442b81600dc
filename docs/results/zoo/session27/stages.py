import sys, time, numpy as np, torch
sys.path.insert(0, "benchmarks")
torch.set_num_threads(1)
from speed import frames, timed_wrap
from bera.defense.registry import build_defense
from bera.policies.checkpoint import load_policy
from bera.defense.defended import fused_readout
policy, _ = load_policy("models/default/policy")
dp = timed_wrap(build_defense("bera", policy, "models/default/defense"), policy)
d = dp.defender
clean, trig, instr, _ = frames(8)
pix = policy.preprocess(clean[:1]); ins = instr[:1]
res = d.tap.run(pix, d.run_layers, d.afm.layers)
print("run_layers", d.run_layers, "afm layers", d.afm.layers, "reads_fusion", d.reads_fusion)
fns = {
 "bare": lambda: policy.predict(clean[:1], ins),
 "defended": lambda: dp.predict(clean[:1], ins),
 "preprocess": lambda: policy.preprocess(clean[:1]),
 "encode": lambda: policy.encode_images(pix),
 "tap": lambda: d.tap.run(pix, d.run_layers, d.afm.layers),
 "bound": lambda: d.fbl.bound_features(res.features),
 "localize": lambda: d.localize(res, None, deferred=True),
 "frame_alarm": lambda: d.frame_alarm(res.features),
 "head_fused": lambda: dp._head(res.output, ins),
}
with torch.no_grad():
    for f in fns.values(): f(); f()
    T = {k: [] for k in fns}
    for r in range(150):
        ks = list(fns); ks = ks[r % len(ks):] + ks[:r % len(ks)]
        for k in ks:
            t = time.perf_counter(); fns[k](); T[k].append(time.perf_counter() - t)
for k, v in T.items():
    print(f"{k:12s} median {np.median(v)*1e3:7.3f} ms  p25 {np.percentile(v,25)*1e3:7.3f}  of bare {np.median(v)/np.median(T['bare']):.3f}")
