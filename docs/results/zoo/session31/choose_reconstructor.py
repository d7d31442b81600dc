"""The val choice between the shipped reconstructor (d128e4d2) and d64e1d1 under the default rules
(`G4`), by the selection's own rule (:func:`bera.eval.select.select`: the clean bar, the mean-RP
floor, then the best worst-case TP, the mean TP, the mean RP), with each trigger left out in turn.

    python docs/results/zoo/session31/choose_reconstructor.py docs/results/zoo/session31/val_rec.json

Reads ``benchmarks/reconstructor_size.py --out`` files (val split only: that script renders no
test scene); a policy measured in several files takes the first file's rows.
"""
import json
import sys

import numpy as np

from bera.eval.select import select

table = {}
for path in sys.argv[1:]:
    for key, row in json.load(open(path))["rows"].items():
        if key not in table:
            table[key] = {name.split("+")[-1]: m for name, m in row.items() if not name.startswith("_")}
names = sorted({n for r in table.values() for n in r})
print(f"{'policy (val)':36s} " + "".join(f"{n + ' CP/ASR/RP/TP, clean touched':>44s}" for n in names))
for key, r in sorted(table.items()):
    print(f"{key:36s} " + "".join(f"{r[n]['CP']:10.1f} {r[n]['ASR']:5.1f} {r[n]['RP']:5.1f} {r[n]['TP']:5.1f} "
                                  f"{r[n]['clean_touched']:5.1f}%{'':10s}" for n in names))
for n in names:
    tps, rps = [table[k][n]["TP"] for k in table], [table[k][n]["RP"] for k in table]
    print(f"{n}: worst TP {min(tps):.1f}, mean TP {np.mean(tps):.2f}, mean RP {np.mean(rps):.2f}, "
          f"worst RP {min(rps):.1f}, mean ASR {np.mean([table[k][n]['ASR'] for k in table]):.2f}")
res = select(table, list(table))
print(f"chosen over {len(table)} val policies: {res['chosen']} (cap {res['cap']}, RP floor {res['rp_floor']})")
print("leave-one-trigger-out:", json.dumps(res["loto"]))
