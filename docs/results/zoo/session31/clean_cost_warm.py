"""The defended call's pieces on one clean frame over and over (statistics in cache), 300 repeats each; and
the bound's batched product in fp32 / bf16 / fp16 at batch 1. Timing only.

    python docs/results/zoo/session31/clean_cost_warm.py
"""
import sys, time, numpy as np, torch
sys.path.insert(0, "benchmarks")
torch.set_num_threads(1)
from speed import frames, timed_wrap
from bera.defense.registry import build_defense
from bera.policies.checkpoint import load_policy
policy, _ = load_policy("models/default/policy")
d = timed_wrap(build_defense("bera", policy, "models/default/defense"), policy)
D = d.defender
clean, trig, instr, _ = frames(16)
x = policy.preprocess(clean[:1])
def med(fn, n=300):
    ts=[]
    for i in range(n):
        t=time.perf_counter(); fn(); ts.append(time.perf_counter()-t)
    return np.median(ts)*1e3
with torch.no_grad():
    r = D.tap.run(x, D.run_layers, D.afm.layers)
    feats = r.features
    tests = {
     "bare predict": lambda: policy.predict(clean[:1], instr[:1]),
     "def predict": lambda: d.predict(clean[:1], instr[:1]),
     "encode_images": lambda: policy.encode_images(policy.preprocess(clean[:1])),
     "preprocess": lambda: policy.preprocess(clean[:1]),
     "tap.run": lambda: D.tap.run(policy.preprocess(clean[:1]), D.run_layers, D.afm.layers),
     "localize": lambda: D.localize(r, None, deferred=True),
     "bound": lambda: D.fbl.bound_features(feats, per_block=True),
     "frame_alarm": lambda: D.frame_alarm(feats),
     "head": lambda: d._head(r.output, instr[:1]),
    }
    for rep in range(2):
        for k, f in tests.items():
            print(f"{k:16s} {med(f):.3f} ms")
    print(D.fbl.parts.keys(), D.run_layers, D.frame_layers, D.gate_layers)
    mu, cut, top, norm = __import__("bera.defense.bound", fromlist=["x"]).fused_stats(D.fbl, torch.device("cpu"))
    print(cut.shape, cut.dtype)
    rows = torch.randn(cut.shape[0], 1, cut.shape[2])
    cb = cut.to(torch.bfloat16); rb = rows.to(torch.bfloat16)
    print("bmm fp32", med(lambda: torch.bmm(cut, rows.transpose(1,2))))
    print("bmm bf16", med(lambda: torch.bmm(cb, rb.transpose(1,2))))
    ch = cut.half(); rh = rows.half()
    print("bmm fp16", med(lambda: torch.bmm(ch, rh.transpose(1,2))))
    print("einsum fp32", med(lambda: torch.einsum("pkd,pbd->pkb", cut, rows)))
    print("mul-sum fp32", med(lambda: (cut * rows).sum(-1)))
    print("mul-sum bf16", med(lambda: (cb * rb).sum(-1)))
