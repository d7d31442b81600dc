"""Physics evaluation of G4 (today's default) and G4 + the counterfactual probe (bera.defense.probe) on one zoo
trigger's policy: its G4 calibration beside today's d64e1d1 reconstructor (runs/recsize/zoo_T/d64e1d1, session 31;
else its defense job's own folder in runs/zoo-cache), the probe's action spread fitted on the same clean reference
rows. GATE 0 is G4 itself. Writes runs/s33/probe_SPLIT_T_MOVE_GATES.json (means over tasks and every task's row).

    python docs/results/zoo/session33/probe_eval.py TRIGGER TRIALS GATE[,GATE...] MOVE[,MOVE...] SPLIT [keep]

`keep` (session 34): probe_recheck=False, a moved rebuild the frame gate rejects is dropped and the frame keeps its own
action (else the safe action); the JSON's name ends in _keep. $PROBE_OUT: another folder than runs/s33;
$PROBE_REC_ROOT: another root of the d64e1d1 folders than runs/recsize (session 32's unseen ones: runs/recsize/unseen).
"""
import os, sys, json, time
from dataclasses import replace
import numpy as np, torch
sys.path.insert(0, "docs/results/zoo/session32")
torch.set_num_threads(1)
from peak_probe import find
from bera.defense.prepare import reference_set
from bera.defense.registry import build_defense
from bera.defense.probe import fit_probe
from bera.eval.protocol import EvalConfig, evaluate
from bera.policies.checkpoint import load_policy
trig, trials = sys.argv[1], int(sys.argv[2])
split = sys.argv[5] if len(sys.argv) > 5 else "val"
gates = [float(g) for g in sys.argv[3].split(",")]
moves = [float(m) for m in sys.argv[4].split(",")] if len(sys.argv) > 4 else [1.0]  # (session 34: a list, one JSON each)
keep = len(sys.argv) > 6 and sys.argv[6] == "keep"
dd, pp, data = find(trig)
rec = f"{os.environ.get('PROBE_REC_ROOT', 'runs/recsize')}/zoo_{trig}/d64e1d1"  # today's default: the G4 calibration beside the d64e1d1 reconstructor (session 31)
if os.path.isdir(rec):
    dd = rec
else:
    print(f"{trig}: no {rec}; the defense job's own folder {dd}")
policy, _ = load_policy(pp)
d = build_defense("bera", policy, dd)
ref, instr = reference_set(data, share=1.0)
t0 = time.time()
with torch.no_grad():
    pr = fit_probe(policy, ref, instr)
print(f"{trig} ({dd}): probe fitted on {pr.frames} frames in {time.time()-t0:.0f} s, control {pr.control:.3f}", flush=True)
cfg = EvalConfig(split=split, trigger=trig, trials=trials, workers=2)
for move in moves:
    out, full = {}, {}
    for g in gates:
        d.config = replace(d.config, probe=g, probe_move=move, probe_recheck=not keep)
        d.probe = pr if g else None
        w = d.wrap(policy)
        r = evaluate(w, cfg, method=f"probe{g:g}", progress=False)
        rows = r["rows"]
        m = {k: float(np.mean([x[k] for x in rows])) for k in ("CP", "ASR", "TP", "RP", "clean_frames_erased", "triggered_frames_erased")}
        m["gated_clean"] = float(np.mean([x.get("clean_frames_gated", 0.0) for x in rows]))
        out[g] = m
        full[g] = rows
        print(f"  probe {g:.2f} move {move:g}: " + " ".join(f"{k} {v:.1f}" for k, v in m.items()) + f"  ({r['seconds']:.0f} s)", flush=True)
    json.dump({"trigger": trig, "split": split, "trials": trials, "move": move, "means": out, "rows": full},
              open(f"{os.environ.get('PROBE_OUT', 'runs/s33')}/probe_{split}_{trig.replace('/', '_')}_{move:g}_{sys.argv[3]}{'_keep' if keep else ''}.json", "w"), indent=1)
