"""Section 5's table, printed from the reconstructor_size.py JSONs given (val split, G4: shipped vs d64e1d1).

    python docs/results/zoo/session30/recsize_table.py docs/results/zoo/session30/recsize_val_*.json
"""
import json, sys

rows = {}
for path in sys.argv[1:]:
    rows.update(json.load(open(path))["rows"])
print("| val policy | shipped d128e4d2 | d64e1d1 | clean erased (both) |")
print("|---|---|---|---|")
for key, r in rows.items():
    cells = {n.rsplit("+", 1)[1]: m for n, m in r.items() if not n.startswith("_")}
    s, d = cells["shipped"], cells["d64e1d1"]
    f = lambda m: f"{m['CP']:.1f} / {m['ASR']:.1f} / {m['RP']:.1f}"
    print(f"| {key} | {f(s)} | {f(d)} | {s['clean_erased']:.1f}% / {d['clean_erased']:.1f}% |")
