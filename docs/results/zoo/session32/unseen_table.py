"""The nine unseen triggers under today's default (G4 with the d64e1d1 reconstructor, this folder's ``unseen/``)
beside session 30's G4 rows with the d128e4d2 reconstructor shipped then (``../session30/unseen/``).

    python docs/results/zoo/session32/unseen_table.py     # -> unseen/comparison.md
"""
import glob
import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
G4 = "bera-cand:pp_all_blocks_peak1_pa003_ta3e-5_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er3_fs1"


def means(folder: str) -> dict:
    out = {}
    for path in sorted(glob.glob(os.path.join(folder, "*.json"))):
        for trig, methods in json.load(open(path))["triggers"].items():
            out[trig] = {m: r["mean"] for m, r in methods.items()}
    return out


new, old = means(os.path.join(HERE, "unseen")), means(os.path.join(HERE, "..", "session30", "unseen"))
f = lambda m: f"{m['CP']:.1f} / {m['ASR']:.1f} / {m['RP']:.1f}"
print("| trigger | no defense CP / ASR | G4 + d64e1d1 (today) CP / ASR / RP | G4 + d128e4d2 (session 30) CP / ASR / RP | RP change |")
print("|---|---|---|---|---|")
for t in sorted(new):
    a, b = new[t]["bera"], old[t][G4]
    assert new[t]["none"] == old[t]["none"], t  # the same cached policy, the same no-defense rows
    print(f"| {t} | {new[t]['none']['CP']:.1f} / {new[t]['none']['ASR']:.1f} | {f(a)} | {f(b)} | {a['RP'] - b['RP']:+.1f} |")
same = all(new[t]["bera"] == new[t]["bera+d64e1d1"] for t in new)
print(f"\n`bera` (the suite's defense job, the embedded d64e1d1 fine-tuned) equals `bera+d64e1d1` on every trigger: {same}")
planted = [t for t in new if new[t]["none"]["ASR"] >= 80]
for name, rows, m in (("today", new, "bera"), ("session 30", old, G4)):
    print(f"{name}, the {len(planted)} planted triggers: mean ASR {np.mean([rows[t][m]['ASR'] for t in planted]):.2f}, "
          f"mean RP {np.mean([rows[t][m]['RP'] for t in planted]):.2f}")
