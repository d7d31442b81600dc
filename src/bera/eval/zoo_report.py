"""The trigger zoo's part of the report: one line per (trigger, method), means over tasks, and the
val-split selection that chose the default (with its leave-one-trigger-out picks)."""

from __future__ import annotations

import numpy as np

METHOD_ORDER = ("none", "bera-paper", "bera-previous", "bera", "bera-chosen", "bera-loto")


def zoo_summary(rows: list[dict]) -> list[dict]:
    """Means over tasks per (zoo trigger, method): CP, ASR, TP, RP, clean / triggered frames erased."""
    out = []
    triggers = list(dict.fromkeys(r.get("zoo_trigger", r["trigger"]) for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    methods = [m for m in METHOD_ORDER if m in methods] + [m for m in methods if m not in METHOD_ORDER]
    for t in triggers:
        for m in methods:
            rs = [r for r in rows if r.get("zoo_trigger", r["trigger"]) == t and r["method"] == m]
            if not rs:
                continue
            line = {"trigger": t, "method": m, "tasks": len(rs)}
            for k in ("CP", "ASR", "TP", "RP", "clean_frames_erased", "triggered_frames_erased"):
                vals = [r[k] for r in rs if r.get(k) is not None]
                line[k] = float(np.mean(vals)) if vals else None
            line["candidate"] = rs[0].get("candidate", "")
            out.append(line)
    return out


def zoo_section(tables: dict, select: dict | None) -> list[str]:
    """Markdown lines for report.md."""
    md = ["## Trigger zoo (test split, means over tasks)", "",
          "Each trigger has its own poisoned policy, reconstructor and calibration. `bera-loto` is the rule "
          "chosen on the val split without that trigger (leave-one-trigger-out); `bera-chosen` the rule chosen "
          "over every development trigger.", "",
          "| trigger | method | CP | ASR | TP | RP | clean frames erased % | triggered frames erased % | rule |",
          "|---|---|---|---|---|---|---|---|---|"]
    f = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
    for s in zoo_summary(tables.get("trigger_zoo", [])):
        md.append(f"| {s['trigger']} | {s['method']} | {f(s['CP'])} | {f(s['ASR'])} | {f(s['TP'])} | {f(s['RP'])} | "
                  f"{f(s['clean_frames_erased'])} | {f(s['triggered_frames_erased'])} | {s['candidate']} |")
    md.append("")
    if select:
        table = select["table"]
        cands = list(next(iter(table.values())))
        # the other readings of the clean bar (bera.eval.select.CLEAN_CAPS), side by side
        other = {c: ch for c, ch in select.get("by_cap", {}).items() if c != select.get("cap")}
        md += ["## Choosing the default (val split, development triggers)", "",
               f"Chosen over every development trigger (best worst-case TP, then mean; clean bar read "
               f"{select.get('cap', 'per_policy')}): **{select['chosen']}**."
               + "".join(f" With the bar read {c}: {ch['chosen']}." for c, ch in other.items()), "",
               "Val TP per trigger and candidate (clean frames erased % in brackets):", "",
               "| trigger | " + " | ".join(cands) + " | chosen without it |"
               + "".join(f" without it, bar {c} |" for c in other), "|---|" + "---|" * (len(cands) + 1 + len(other))]
        for t, row in table.items():
            md.append(f"| {t} | " + " | ".join(f"{row[c]['TP']:.1f} ({row[c]['clean_erased']:.0f})" for c in cands)
                      + f" | {select['loto'].get(t, '-')} |" + "".join(f" {ch['loto'].get(t, '-')} |" for ch in other.values()))
        worst = {c: min(table[t][c]["TP"] for t in table) for c in cands}
        mean = {c: float(np.mean([table[t][c]["TP"] for t in table])) for c in cands}
        pad = " |" * len(other)
        md += ["| worst case | " + " | ".join(f"{worst[c]:.1f}" for c in cands) + " | |" + pad,
               "| mean | " + " | ".join(f"{mean[c]:.1f}" for c in cands) + " | |" + pad, ""]
    return md
