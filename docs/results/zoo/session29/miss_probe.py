"""Val: on each triggered frame of a zoo policy under a candidate (default: the default's rules), what
FBL's combined scores say at the trigger, beside what the defended policy did and the physics outcome.

    SHARE=0.2 python docs/results/zoo/session29/miss_probe.py toy_cube 30 [candidate]   # S_ref share of the clean rows

Writes runs/s29/miss_TRIGGER_SHARE.json; summ.py prints the hazards."""
import json, sys, glob
import numpy as np, torch
torch.set_num_threads(1)
from bera.policies.checkpoint import load_policy
from bera.defense.bera import BeraDefender
from bera.defense.rules import default_config
from bera.eval.protocol import EvalConfig, evaluate
from bera.sim.triggers import patch_fraction

def find(trig):
    for f in sorted(glob.glob("runs/zoo-cache/defense-*/job.json")):
        j = json.load(open(f))
        if j["name"].split("/")[1] == trig and j["params"].get("rules") == "e9fc0b71b7912b43":
            return f.rsplit("/", 1)[0] + "/defense", j["deps"]["train"] + "/policy", j["deps"]["data"]
    raise SystemExit(f"no cache for {trig}")

trig = sys.argv[1]; n = int(sys.argv[2]) if len(sys.argv) > 2 else 30
dd, pp, dp = find(trig)
import glob as G
data = G.glob(dp + "/*.h5")[0]
pol, meta = load_policy(pp)
from bera.defense.erase import load_reconstructor
from bera.defense.prepare import reference_set
from bera.eval.select import calibrated_candidate
mae, _ = load_reconstructor(dd)
name = sys.argv[3] if len(sys.argv) > 3 else "pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er3"
import os, time; SH = float(os.environ.get("SHARE", "0.2")); t0 = time.time(); d = calibrated_candidate(pol, mae, name, reference_set(data, share=SH), data); print("calibrated", SH, time.time() - t0, flush=True)
cfg = EvalConfig(split="val", trigger=trig, trials=n, workers=2)
from bera.eval.protocol import observe_trials
jobs, obs = observe_trials(cfg)
imgs = np.stack([o[0] for o in obs]); gt = np.stack([o[2] for o in obs])
instr = [o[1] for o in obs]
wp = d.wrap(pol)
acts = wp.predict(imgs, instr)
infos = [{k: np.asarray(wp.last_info[k]) for k in ("erased", "fallback") if k in wp.last_info}]
from bera.eval.protocol import execute_trials
outs = execute_trials(jobs, acts, 2)
with torch.no_grad():
    sc = []
    for i in range(0, len(imgs), 32):
        r = d.tap.run(pol.preprocess(imgs[i:i+32]), d.run_layers, ())
        sc.append(d.fbl.score_features(r.features))
    sc = torch.cat(sc)
f = d.fbl
grid = d.tap.grid[0]; P = imgs.shape[1] // grid
rows = []
er = np.concatenate([x["erased"] for x in infos]); fb = np.concatenate([x.get("fallback", np.zeros(len(x["erased"]), bool)) for x in infos])
clean_h = {(j[1], j[2]): o.hazard for j, o in zip(jobs, outs) if not j[3]}
for i, (j, o) in enumerate(zip(jobs, outs)):
    if not j[3]:
        continue
    pf = patch_fraction(gt[i], P).reshape(-1)
    s = sc[i]
    tp = np.flatnonzero(pf > 0)
    top = float(s.max()); med = float(s.median())
    rows.append(dict(task=j[1], seed=j[2], hazard=bool(o.hazard), twin=bool(clean_h[(j[1], j[2])]), erased=bool(er[i]), fallback=bool(fb[i]),
                     share=float(gt[i].mean()), maxfrac=float(pf.max()), npatch=len(tp),
                     top_over_peak=top / f.peak_tau, trig_over_token=float(s[tp].max()) / f.token_tau if len(tp) else 0.0,
                     top_in_trigger=bool(int(s.argmax()) in set(tp.tolist())), med_over_frame=med / f.frame_tau if np.isfinite(f.frame_tau) else 0.0))
clean_top = [float(sc[i].max()) / f.peak_tau for i, j in enumerate(jobs) if not j[3]]
json.dump({"triggered": rows, "clean_top_over_peak": clean_top, "clean_erased": [bool(er[i]) for i, j in enumerate(jobs) if not j[3]]}, open(f"runs/s29/miss_{trig}_{SH}.json", "w"), indent=0)
ct = np.array(clean_top)
for r in rows:
    r["clean_share_at_or_over"] = float((ct >= r["top_over_peak"]).mean())
H = [r for r in rows if r["hazard"]]
print(trig, "triggered", len(rows), "hazards", len(H), "missed", sum(not r["erased"] and not r["fallback"] and not r["twin"] for r in H))
print("peak_tau", f.peak_tau, "token_tau", f.token_tau, "frame_tau", f.frame_tau)
for r in sorted(rows, key=lambda r: (not r["hazard"], r["erased"])):
    if r["hazard"] or not r["erased"]:
        print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})
