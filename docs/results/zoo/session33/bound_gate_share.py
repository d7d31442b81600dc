"""Clean val frames of the embedded default: the share whose bound (every block, combined) stays under the probe's gate
(probe x the peak gate), so the probe needs no exact score on them, and the (block, position, frame) bounds over it.

    python docs/results/zoo/session33/bound_gate_share.py     # -> bound_gate_share.txt
"""
import sys, numpy as np, torch
sys.path.insert(0, "benchmarks")
torch.set_num_threads(1); torch.set_grad_enabled(False)
from speed import frames
from bera.defense.registry import build_defense
from bera.policies.checkpoint import load_policy
policy, _ = load_policy("models/default/policy")
d = build_defense("bera", policy, "models/default/defense")
clean = frames(96, trigger=False, split="val", offset=0)
f = d.fbl
bmax, smax, pairs = [], [], []
for i in range(0, 96, 8):
    r = d.tap.run(policy.preprocess(clean[i:i+8]), d.run_layers, ())
    per = f.bound_features(r.features, per_block=True)
    bmax.append(per.amax(0).amax(1)); smax.append(f.score_features(r.features).amax(1)); pairs.append(per)
bmax, smax = torch.cat(bmax).numpy(), torch.cat(smax).numpy()
per = torch.cat(pairs, 1)
print(f"peak gate {f.peak_tau:.3f}, floor {f.hit_floor():.3f}")
for g in (0.5, 0.4, 0.3):
    t = g * f.peak_tau
    print(f"probe {g}: gate {t:.3f}; clean frames with bound max over it {np.mean(bmax > t):.3f}, exact max over it {np.mean(smax > t):.3f}; "
          f"(block, position, frame) bounds over it {float((per > t).float().mean()):.4f}")
