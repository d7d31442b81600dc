import sys, time, numpy as np, torch
sys.path.insert(0, "benchmarks")
torch.set_num_threads(1)
from speed import frames, timed_wrap
from bera.defense.registry import build_defense
from bera.policies.checkpoint import load_policy
from bera.defense import bound as B
policy, _ = load_policy("models/default/policy")
d = build_defense("bera", policy, "models/default/defense")
clean, trig, instr, _ = frames(8)
mu, cut, top, norm = B.fused_stats(d.fbl, torch.device("cpu"))
P = d.fbl.prec if d.fbl.prec.ndim == 3 else None
mu0 = d.fbl.mu
for bs in (1, 2, 3, 4, 8):
    pix = policy.preprocess(clean[:bs])
    res = d.tap.run(pix, d.run_layers, d.afm.layers)
    x = torch.stack([res.features[l] for l in (d.fbl.config.layer, *d.fbl.parts)])
    diff = x - mu[:, None]; L, b, m, dd = diff.shape
    bn = lambda: torch.bmm(cut, diff.permute(0, 2, 3, 1).reshape(L * m, dd, b)).square().sum(1)
    bv = lambda: torch.bmm(diff.permute(0, 2, 1, 3).reshape(L * m, b, dd), cut.transpose(1, 2)).square().sum(-1)
    r0 = res.features[d.fbl.config.layer] - mu0
    en = lambda: torch.linalg.vecdot(torch.bmm(P, r0.permute(1, 2, 0)), r0.permute(1, 2, 0), dim=1)
    eo = lambda: torch.linalg.vecdot(torch.bmm(r0.transpose(0, 1), P).transpose(0, 1), r0)
    T = {k: [] for k in ("bound_PT", "bound_view", "exact_Pr", "exact_rP")}
    fs = dict(zip(T, (bn, bv, en, eo)))
    with torch.no_grad():
        for r in range(40):
            ks = list(T)[r % 4:] + list(T)[:r % 4]
            for k in ks:
                d.tap.run(pix, d.run_layers, d.afm.layers)
                t = time.perf_counter(); fs[k](); T[k].append(time.perf_counter() - t)
    print(bs, {k: round(float(np.median(v)) * 1e3, 3) for k, v in T.items()})
