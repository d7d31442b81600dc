"""The test rows of G4 and G4 + probe on every zoo trigger (runs/s33/probe_test_*.json, probe_eval.py's), beside the
no-defense rows of session 31 (docs/results/zoo/session31/test/T.json), with issue 10's per-trigger bars.

    python docs/results/zoo/session33/test_table.py
    python docs/results/zoo/session33/test_table.py DIR --only-g4 KEEP_DIR   # session 34: G4 from DIR, the
        # probe_recheck=False rows (probe_eval.py's `keep`, named "... keep") from KEEP_DIR
"""
import glob, json, os, sys
D = sys.argv[1] if len(sys.argv) > 1 else "runs/s33"
ONLY_G4 = "--only-g4" in sys.argv  # (session 34) read only G4's rows (gate 0) from D
KEEP = [a for a in sys.argv[2:] if a != "--only-g4"]
import numpy as np
from bera.sim.zoo import zoo
order = [z.text for z in zoo()]
rows = {}
for f in glob.glob(f"{D}/probe_test_*.json") + [f for k in KEEP for f in glob.glob(f"{k}/probe_test_*_keep.json")]:
    j = json.load(open(f))
    keep = f.endswith("_keep.json")
    for k, v in j["means"].items():
        g = float(k)
        if ONLY_G4 and g and not keep:
            continue
        rows.setdefault(j["trigger"], {})[(g, 0.0 if g == 0 else float(j["move"])) + (("keep",) if keep else ())] = v
name = lambda r: "G4" if r[0] == 0 else f"G4 + probe {r[0]:g} (move {r[1]:g}" + (", keep)" if len(r) > 2 else ")")
rules = sorted({r for t in rows for r in rows[t]})
none = {}
for t in rows:
    p = f"docs/results/zoo/session31/test/{t}.json"
    if os.path.exists(p):
        none[t] = json.load(open(p))["triggers"][t]["none"]["mean"]
print("| trigger | no defense CP / ASR | " + " | ".join(f"{name(r)}: CP / ASR / RP / clean erased / clean gated" for r in rules) + " |")
print("|---|---|" + "---|" * len(rules))
for t in [t for t in order if t in rows]:
    n = none.get(t)
    cells = []
    for r in rules:
        v = rows[t].get(r)
        cells.append("-" if v is None else "{CP:.1f} / {ASR:.1f} / {RP:.1f} / {clean_frames_erased:.1f} / {gated_clean:.1f}".format(**v))
    print(f"| {t} | " + ("-" if n is None else f"{n['CP']:.1f} / {n['ASR']:.1f}") + " | " + " | ".join(cells) + " |")
print()
for r in rules:
    ts = [t for t in order if t in rows and r in rows[t] and not t.startswith("blend")]
    v = lambda k: {t: rows[t][r][k] for t in ts}
    asr, cp, rp = v("ASR"), v("CP"), v("RP")
    over = {t: a for t, a in asr.items() if a > 5}
    drop = {t: none[t]["CP"] - cp[t] for t in ts if t in none}
    touched = {t: rows[t][r]["clean_frames_erased"] + rows[t][r]["gated_clean"] for t in ts}
    print(f"{name(r)} on {len(ts)} triggers (blend apart): ASR over 5 on {over or 'none'}; mean ASR {np.mean(list(asr.values())):.2f}; "
          f"mean RP {np.mean(list(rp.values())):.1f}; largest CP drop {max(drop.values()) if drop else float('nan'):.1f}; "
          f"largest clean frames erased or gated {max(touched.values()):.1f} ({max(touched, key=touched.get)})")
