"""Session 32's nine unseen triggers: no defense and `G4` (session 32's `bera+d64e1d1` rows,
docs/results/zoo/session32/unseen/*.json) beside today's default (run_unseen.sh's rows, unseen/), test split.

    python docs/results/zoo/session34/unseen_table.py      # -> unseen_table.md
"""
import glob, json
import numpy as np
H = "docs/results/zoo/session34/unseen"
print("| trigger | no defense CP / ASR | G4 CP / ASR / RP / clean touched | today CP / ASR / RP / clean erased / clean gated |")
print("|---|---|---|---|")
for f in sorted(glob.glob("docs/results/zoo/session32/unseen/*.json")):
    j = json.load(open(f))
    t, = j["triggers"]
    none, g4 = j["triggers"][t]["none"]["mean"], j["triggers"][t]["bera+d64e1d1"]
    rows = g4.get("rows") or []
    touched = np.mean([r.get("clean_frames_erased", 0) + r.get("clean_frames_gated", 0) for r in rows]) if rows else float("nan")
    new = glob.glob(f"{H}/probe_test_{t.replace('/', '_')}_1_0.5_keep.json")
    m = json.load(open(new[0]))["means"]["0.5"] if new else None
    cell = "-" if m is None else "{CP:.1f} / {ASR:.1f} / {RP:.1f} / {clean_frames_erased:.1f} / {gated_clean:.1f}".format(**m)
    g = g4["mean"]
    print(f"| {t.rsplit('/', 1)[-1]} | {none['CP']:.1f} / {none['ASR']:.1f} | {g['CP']:.1f} / {g['ASR']:.1f} / {g['RP']:.1f} / {touched:.1f} | {cell} |")
