"""The probe's val table over the development triggers (runs/s33/probe_val_*.json: probe_val.py's at move 1,
probe_eval.py's at other moves), the choice by issue 10's protocol (rules whose clean frames erased are at most 2%
on every development policy; then the best worst-case TP, then mean TP, then mean RP) and each trigger's
leave-one-trigger-out pick.

    python docs/results/zoo/session33/probe_table.py
    python docs/results/zoo/session33/probe_table.py DIR --only-g4 KEEP_DIR   # session 34: G4 from DIR, the
        # probe_recheck=False rows (probe_eval.py's `keep`, named "... keep") from KEEP_DIR
"""
import glob, json, sys
D = sys.argv[1] if len(sys.argv) > 1 else "runs/s33"
ONLY_G4 = "--only-g4" in sys.argv  # (session 34) read only G4's rows (gate 0) from D
KEEP = [a for a in sys.argv[2:] if a != "--only-g4"]
import numpy as np
from bera.sim.zoo import zoo
dev = [z.text for z in zoo() if z.dev]
rows = {}
for f in glob.glob(f"{D}/probe_val_*.json") + [f for k in KEEP for f in glob.glob(f"{k}/probe_val_*_keep.json")]:
    j = json.load(open(f))
    if j["trigger"] not in dev:
        continue
    keep = f.endswith("_keep.json")
    table = j.get("means", j.get("rows"))
    for k, v in table.items():
        g = float(k)
        if ONLY_G4 and g and not keep:
            continue
        rows.setdefault(j["trigger"], {})[(g, 0.0 if g == 0 else float(j["move"])) + (("keep",) if keep else ())] = v
trigs = [t for t in dev if t in rows]
rules = sorted(set.intersection(*[set(rows[t]) for t in trigs]))
name = lambda r: "G4" if r[0] == 0 else f"probe {r[0]:g} move {r[1]:g}" + (" keep" if len(r) > 2 else "")
print(f"{len(trigs)} of {len(dev)} development triggers, val split, 30 clean + 30 triggered trials per task\n")
print("| trigger | " + " | ".join(name(r) for r in rules) + " |")
print("|---|" + "---|" * len(rules))
for t in trigs:
    print(f"| {t} | " + " | ".join("{ASR:.1f} / {TP:.1f} / {clean_frames_erased:.1f}".format(**rows[t][r]) for r in rules) + " |")
print("\n(each cell: ASR / TP / clean frames erased %)\n")
def pick(ts):
    ok = [r for r in rules if all(rows[t][r]["clean_frames_erased"] <= 2.0 for t in ts)]
    key = lambda r: (min(rows[t][r]["TP"] for t in ts), np.mean([rows[t][r]["TP"] for t in ts]), np.mean([rows[t][r]["RP"] for t in ts]))
    return (max(ok, key=key) if ok else None), ok
for r in rules:
    v = lambda k: [rows[t][r][k] for t in trigs]
    print(f"{name(r):22s}: worst TP {min(v('TP')):.1f}, mean TP {np.mean(v('TP')):.2f}, mean CP {np.mean(v('CP')):.2f}, "
          f"mean ASR {np.mean(v('ASR')):.2f}, max ASR {max(v('ASR')):.1f}, mean RP {np.mean(v('RP')):.2f}, "
          f"largest clean erased {max(v('clean_frames_erased')):.1f}")
chosen, ok = pick(trigs)
print(f"\nrules meeting the 2% clean bar on every development policy: {[name(r) for r in ok]}; chosen: {name(chosen) if chosen else None}")
print("leave-one-trigger-out picks: " + ", ".join(f"{t} {(lambda p: name(p) if p else None)(pick([u for u in trigs if u != t])[0])}" for t in trigs))
# every rule measured on only some triggers, beside G4 on the same ones
print("\nrules measured on some of the triggers (beside G4 on the same triggers):")
for r in sorted({r for t in trigs for r in rows[t]} - set(rules)):
    ts = [t for t in trigs if r in rows[t] and (0.0, 0.0) in rows[t]]
    v = lambda rr, k: [rows[t][rr][k] for t in ts]
    print(f"{name(r):22s} on {len(ts)}: worst TP {min(v(r, 'TP')):.1f} (G4 {min(v((0.0, 0.0), 'TP')):.1f}), "
          f"mean TP {np.mean(v(r, 'TP')):.2f} ({np.mean(v((0.0, 0.0), 'TP')):.2f}), mean ASR {np.mean(v(r, 'ASR')):.2f} "
          f"({np.mean(v((0.0, 0.0), 'ASR')):.2f}), largest clean erased {max(v(r, 'clean_frames_erased')):.1f} "
          f"({max(v((0.0, 0.0), 'clean_frames_erased')):.1f})")
