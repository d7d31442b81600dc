"""The README's headline table, printed from this folder's `bera bench` results (means over the four tasks).

    python docs/results/paper/table1_refresh_s30/headline.py [FOLDER]

FOLDER: another `bera bench` run's folder with a `results.json` (default: this one).
"""
import json, os, sys

LABEL = {"none": "no defense", "bera": "**Bera (default rules)**",
         "bera-tokens": "Bera, the default's FBL without the frame gate (`bera-tokens`)",
         "bera-previous": "Bera, the pre-zoo default (`bera-previous`)", "bera-paper": "Bera, the paper's rules as written (`bera-paper`)",
         "bera-no-fbl": "Bera without FBL (AFM alone)", "bera-no-decoder": "Bera without decoder (zeroed patches)",
         "bera-mean-fill": "Bera, mean colour fill (no reconstructor)", "bera-random": "random tokens + decoder"}
ORDER = ["none", "bera", "bera-tokens", "bera-previous", "bera-paper", "bera-no-fbl", "bera-no-decoder", "bera-mean-fill", "bera-random"]
folder = sys.argv[1] if len(sys.argv) > 1 else os.path.dirname(os.path.abspath(__file__))
t = json.load(open(os.path.join(folder, "results.json")))["tables"]
rows = {}
for r in t["table1"] + t["ablation"]:
    rows.setdefault((r["policy"], r["method"]), {})[r["task"]] = r  # a method in both tables: the same jobs
print("| policy | method | CP | ASR | TP | RP | clean frames erased / gated |")
print("|---|---|---|---|---|---|---|")
for fam in ("reference", "regress"):
    for m in ORDER:
        rs = list(rows.get((fam, m), {}).values())
        if not rs:
            continue
        mean = lambda k: sum(x[k] for x in rs) / len(rs)
        cells = [f"{mean(k):.1f}" for k in ("CP", "ASR", "TP", "RP")]
        if m == "bera":
            cells = [f"**{c}**" for c in cells]
        loc = "-"
        if "clean_frames_erased" in rs[0]:
            loc = f"{mean('clean_frames_erased'):.1f}%"
            if "clean_frames_gated" in rs[0]:
                loc += f" / {mean('clean_frames_gated'):.1f}%"
        print(f"| {fam} | {LABEL[m]} | {' | '.join(cells)} | {loc} |")
print()
for fam in ("reference", "regress"):
    per = rows[(fam, "bera")]
    print(f"Bera per task, {fam} (CP / ASR / RP): " + "; ".join(
        f"{k} {per[k]['CP']:.1f} / {per[k]['ASR']:.1f} / {per[k]['RP']:.1f}" for k in per))
