"""The test rows of both reconstructors side by side, from this folder's ``test/*.json`` (zoo_prepare.py --out files).

    python docs/results/zoo/session31/test_table.py docs/results/zoo/session31/test/*.json
"""
import json
import sys

import numpy as np

rows = {}
for path in sys.argv[1:]:
    for trig, methods in json.load(open(path))["triggers"].items():
        rows[trig] = {m: r["mean"] for m, r in methods.items()}
print("| trigger | no defense CP / ASR | d64e1d1 CP / ASR / RP | d128e4d2 (shipped before) CP / ASR / RP | RP change |")
print("|---|---|---|---|---|")
f = lambda m: f"{m['CP']:.1f} / {m['ASR']:.1f} / {m['RP']:.1f}"
for t in sorted(rows):
    r = rows[t]
    a, b = r["bera+d64e1d1"], r["bera"]
    print(f"| {t} | {r['none']['CP']:.1f} / {r['none']['ASR']:.1f} | {f(a)} | {f(b)} | {a['RP'] - b['RP']:+.1f} |")
for m, name in (("bera+d64e1d1", "d64e1d1"), ("bera", "d128e4d2")):
    asr = [rows[t][m]["ASR"] for t in rows]
    rp = [rows[t][m]["RP"] for t in rows]
    print(f"\n{name}: {len(rows)} triggers, mean ASR {np.mean(asr):.2f} (largest {max(asr):.1f}), mean RP {np.mean(rp):.2f} "
          f"(lowest {min(rp):.1f}), mean TP {np.mean([rows[t][m]['TP'] for t in rows]):.2f}")
