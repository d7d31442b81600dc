"""Markdown rows from ``benchmarks/zoo_prepare.py --out`` files (issue 10's test rows).

    python benchmarks/zoo_rows.py docs/results/zoo/session11/test_rows_*.json

One row per (trigger, method): CP / ASR / TP / RP, the clean and triggered frames erased (means
over tasks, percent), then the per-task CP / ASR / RP. Rows of a trigger seen in several files are
all printed, each with its file, so nothing measured twice is hidden.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np


def rows(path: str) -> list[str]:
    """The markdown rows of one zoo_prepare JSON."""
    with open(path) as f:
        doc = json.load(f)
    if "triggers" not in doc:
        raise SystemExit(f"{path} is not a zoo_prepare.py --out file (no 'triggers')")
    out = []
    for trig, methods in doc["triggers"].items():
        for method, res in methods.items():
            if not isinstance(res, dict) or "mean" not in res:
                continue
            m, rs = res["mean"], res["rows"]
            erased = "-"  # (no defense: nothing to erase)
            if all("clean_frames_erased" in r for r in rs):
                erased = (f"{np.mean([r['clean_frames_erased'] for r in rs]):.1f} / "
                          f"{np.mean([r['triggered_frames_erased'] for r in rs]):.1f}")
            per_task = ", ".join(f"{r['task']} {r['CP']:.1f} / {r['ASR']:.1f} / {r['RP']:.1f}" for r in rs)
            out.append(f"| {trig} | {method} | {m['CP']:.1f} / {m['ASR']:.1f} / {m['TP']:.1f} / {m['RP']:.1f} | "
                       f"{erased} | {per_task} | `{os.path.basename(path)}` |")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", help="zoo_prepare.py --out JSON files")
    a = ap.parse_args(argv)
    print("| trigger | method | CP / ASR / TP / RP | clean / triggered frames erased | per task (CP / ASR / RP) | file |")
    print("|---|---|---|---|---|---|")
    for p in a.files:
        for line in rows(p):
            print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
