"""How tight a lower bound from the bound's kept directions is on triggered frames (median open)."""
import sys; sys.path.insert(0, "benchmarks")
import numpy as np, torch
torch.set_num_threads(1)
from speed import frames
from bera.policies.checkpoint import load_policy
from bera.defense.bera import BeraDefender
from bera.defense import bound as B
from bera.sim.triggers import parse_trigger
pol, _ = load_policy("models/default/policy")
d = BeraDefender.load("models/default/defense", pol)
fbl = d.fbl
blocks = [(fbl.config.layer, fbl, fbl.scale), *((l, p, p.token_tau) for l, p in fbl.parts.items())]
for t in sys.argv[1:]:
    clean, trig, instr, _ = frames(8, spec=parse_trigger(t))
    with torch.no_grad():
        r = d.tap.run(pol.preprocess(trig), d.run_layers, ())
    lows, ups, exs = [], [], []
    for layer, f, norm in blocks:
        x = r.features[layer]
        diff = x - f.mu  # (B, M, d)
        w, v = torch.linalg.eigh(f.prec.double())  # (M, d), (M, d, d)
        k = int(f.prec.shape[-1] * 0.25)
        q = torch.einsum("mdk,bmd->bmk", v[:, :, :k].float(), diff)  # (B, M, k)
        r2 = diff.square().sum(-1)
        qk2 = q.square().sum(-1)
        low = (q.square() * w[None, :, :k].float()).sum(-1) + w[None, :, k].float() * (r2 - qk2).clamp_min(0)
        up = (q.square() * w[None, :, :k].float()).sum(-1) + w[None, :, -1].float() * (r2 - qk2).clamp_min(0)
        ex = f.score(x)
        lows.append(low / norm); ups.append(up / norm); exs.append(ex / norm)
        print(t, layer, "spread lam_max/w_k+1 median %.1f" % float((w[:, -1] / w[:, k]).median()))
    low = torch.stack(lows).amax(0); up = torch.stack(ups).amax(0); ex = torch.stack(exs).amax(0)
    for i in range(4):
        print(t, i, "med low %.3f exact %.3f up %.3f" % (low[i].median(), ex[i].median(), up[i].median()),
              "ratio low/exact med %.2f" % float((low[i] / ex[i]).median()))
