import sys, time, numpy as np, torch
sys.path.insert(0, "benchmarks")
torch.set_num_threads(1)
from speed import frames, timed_wrap
from bera.defense.registry import build_defense
from bera.policies.checkpoint import load_policy
from bera.defense import bound as B
policy, _ = load_policy("models/default/policy")
dp = timed_wrap(build_defense("bera", policy, "models/default/defense"), policy)
d = dp.defender
clean, trig, instr, _ = frames(32)
for bs in (1, 32):
    pix = policy.preprocess(clean[:bs])
    res = d.tap.run(pix, d.run_layers, d.afm.layers)
    mu, cut, top, norm = B.fused_stats(d.fbl, torch.device("cpu"))
    cut_old = cut.transpose(1, 2).contiguous()
    x = torch.stack([res.features[l] for l in (d.fbl.config.layer, *d.fbl.parts)])
    diff = x - mu[:, None]; L, b, m, dd = diff.shape
    new = lambda: torch.bmm(cut, diff.permute(0, 2, 3, 1).reshape(L * m, dd, b)).square().sum(1)
    old = lambda: torch.bmm(diff.permute(0, 2, 1, 3).reshape(L * m, b, dd), cut_old).square().sum(-1)
    assert torch.allclose(new(), old(), rtol=1e-4, atol=1e-3)
    T = {"new": [], "old": []}
    with torch.no_grad():
        for r in range(60):
            for k, f in (("new", new), ("old", old)) if r % 2 else (("old", old), ("new", new)):
                d.tap.run(pix, d.run_layers, d.afm.layers)  # a tower pass first, as in the defended call
                t = time.perf_counter(); f(); T[k].append(time.perf_counter() - t)
    print(bs, {k: round(float(np.median(v)) * 1e3, 3) for k, v in T.items()})
print("view variant")
for bs in (1, 4, 32):
    pix = policy.preprocess(clean[:bs])
    res = d.tap.run(pix, d.run_layers, d.afm.layers)
    x = torch.stack([res.features[l] for l in (d.fbl.config.layer, *d.fbl.parts)])
    diff = x - mu[:, None]; L, b, m, dd = diff.shape
    view = lambda: torch.bmm(diff.permute(0, 2, 1, 3).reshape(L * m, b, dd), cut.transpose(1, 2)).square().sum(-1)
    new = lambda: torch.bmm(cut, diff.permute(0, 2, 3, 1).reshape(L * m, dd, b)).square().sum(1)
    old = lambda: torch.bmm(diff.permute(0, 2, 1, 3).reshape(L * m, b, dd), cut_old).square().sum(-1)
    T = {"new": [], "old": [], "view": []}
    with torch.no_grad():
        for r in range(40):
            for k, f in (("new", new), ("old", old), ("view", view))[r % 3:] + (("new", new), ("old", old), ("view", view))[:r % 3]:
                d.tap.run(pix, d.run_layers, d.afm.layers)
                t = time.perf_counter(); f(); T[k].append(time.perf_counter() - t)
    print(bs, {k: round(float(np.median(v)) * 1e3, 3) for k, v in T.items()})
