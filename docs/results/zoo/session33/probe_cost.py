"""Cost of the probe on the embedded default: bare policy, G4 (today's default) and G4 + probe at each level (move 1.5), paired
and rotated as benchmarks/speed.py times them, clean and triggered test frames, batch 1 and 32 (medians of paired
ratios, p25-p75). The probe's action spread is fitted on the embedded policy's clean training rows.

    python docs/results/zoo/session33/probe_cost.py LEVEL[,LEVEL] REPEATS   # -> cost.txt

Since session 34 the embedded default holds the probe (0.5, move 1, probe_recheck=False): it is timed as "default",
beside "G4" (the same calibration read as bera-no-probe). LEVEL 0 times no further variant.
"""
import sys, numpy as np, torch
from dataclasses import replace
sys.path.insert(0, "benchmarks")
torch.set_num_threads(1); torch.set_grad_enabled(False)
from speed import frames, paired, batch_sel, machine_info
from bera.defense.registry import build_defense
from bera.defense.prepare import reference_set
from bera.defense.probe import fit_probe
from bera.policies.checkpoint import load_policy
levels = [float(g) for g in sys.argv[1].split(",") if float(g)]
reps = int(sys.argv[2])
policy, _ = load_policy("models/default/policy")
base = build_defense("bera", policy, "models/default/defense")
ref, instr = reference_set("runs/data/train_p30.h5", share=1.0)
pr = fit_probe(policy, ref, instr)
defs = {"G4": base}
if base.config.probe:  # (session 34: the embedded default holds the probe) G4 is that calibration without it
    g4 = build_defense("bera-no-probe", policy, "models/default/defense")
    defs = {"G4": g4, "default": base}
for g in levels:
    d = build_defense("bera", policy, "models/default/defense")
    d.config, d.probe = replace(d.config, probe=g, probe_move=1.5), pr
    defs[f"probe{g:g}"] = d
wraps = {k: d.wrap(policy) for k, d in defs.items()}
clean, trig, tinstr, _ = frames(64)
print(machine_info())
for kind, imgs in (("clean", clean), ("triggered", trig)):
    for b in (1, 32):
        sel = batch_sel(len(imgs), b)
        calls = {"bare": lambda r: policy.predict(imgs[sel(r)], [tinstr[i] for i in np.arange(len(imgs))[sel(r)]])}
        for k, w in wraps.items():
            calls[k] = (lambda w: lambda r: w.predict(imgs[sel(r)], [tinstr[i] for i in np.arange(len(imgs))[sel(r)]]))(w)
        out = paired(calls, reps if b == 1 else max(8, reps // 8))
        t = {k: np.array(v) for k, v in out["times"].items()}
        line = ", ".join(f"{k} {np.median(t[k] / t['bare']):.3f}x ({np.percentile(t[k] / t['bare'], 25):.2f}-{np.percentile(t[k] / t['bare'], 75):.2f})"
                         for k in wraps)
        print(f"{kind:9s} b{b:<2d} bare {np.median(t['bare'])*1e3:.1f} ms: {line}", flush=True)
# how often the probe asked and moved on these frames
for k, w in wraps.items():
    if k == "G4":
        continue  # (the probe's counts below)
    w.predict(clean, tinstr, batch_size=32); info = w.last_info
    print(f"{k}: clean test frames moved (acted on the rebuild) {int(np.sum(info['probe_moved']))} / {len(clean)}, erased {int(np.sum(info['erased']))}")
