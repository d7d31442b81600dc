"""The zoo's val-split selection on the triggers whose policies are already prepared.

    python benchmarks/zoo_select.py --cache runs/cache --triggers red_bottle_cap,two_tone_soft@0.05 --trials 10
    python benchmarks/zoo_select.py --embedded checkerboard@0.1=models/default,runs/data/train_p30.h5

Looks up each trigger's prepared jobs (``bera bench --suite zoo --stage prepare``) in the cache,
runs :func:`bera.eval.select.measure_trigger` for every candidate on the **val** split, prints
the table (TP, ASR, RP, clean frames erased) and the choice (best worst-case TP, then mean) with
its leave-one-trigger-out picks, and writes them as JSON. Test scenes are never rendered.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch


def main() -> int:
    from bera.defense.prepare import reference_set
    from bera.eval.select import (CANDIDATES, CLEAN_CAPS, SelectConfig, embedded_policy, measure_trigger, policy_key,
                                  prepared_trigger, select)
    from bera.eval.suite import Graph, suite
    from bera.sim.tasks import TASKS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--suite", default="zoo", help="the zoo suite whose prepared jobs are looked up (zoo, zoo-finetune)")
    ap.add_argument("--triggers", default="", help="comma-separated zoo trigger texts")
    ap.add_argument("--embedded", action="append", default=[], metavar="TRIGGER=FOLDER,DATA",
                    help="also a policy already built outside the cache: FOLDER holds policy/ and defense/ "
                         "(e.g. models/default), DATA its training set (its clean rows are the reference); "
                         "the row is labelled 'TRIGGER [FOLDER]'")
    ap.add_argument("--include", action="append", default=[], metavar="JSON",
                    help="triggers already measured by an earlier run of this script (its --out), chosen over "
                         "together with the new ones (same trials); a trigger in several files gets the union of "
                         "their candidates, and the choice is over the --candidates measured on every trigger")
    ap.add_argument("--candidates", default=",".join(CANDIDATES))
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--tasks", default="")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--cap", default=None, choices=CLEAN_CAPS,
                    help="how the 2%% clean-frame bar is read (bera.eval.select.CLEAN_CAPS; default: 'bound' with "
                         "--clean-share, the reading that chose the default, else 'pooled'); all are reported "
                         "('bound' where every row has a --clean-share)")
    ap.add_argument("--clean-share", action="append", default=[], metavar="JSON",
                    help="benchmarks/clean_share.py's --out: each (policy, candidate)'s clean frames touched on many "
                         "clean val scenes, read by the 'bound' clean cap")
    ap.add_argument("--out", default="runs/bench/zoo_select.json")
    ap.add_argument("--markdown", default="", help="also write the table, the choice and the leave-one-trigger-out "
                                                   "picks as markdown to this file")
    a = ap.parse_args()
    a.cap = a.cap or ("bound" if a.clean_share else "pooled")
    if a.threads:
        torch.set_num_threads(a.threads)
    cache = os.path.abspath(a.cache)
    g = Graph(suite(a.suite)).build()
    cfg = SelectConfig(candidates=tuple(c for c in a.candidates.split(",") if c), trials=a.trials,
                       tasks=tuple(t for t in a.tasks.split(",") if t))
    table, t0 = {}, time.perf_counter()
    for t in [t for t in a.triggers.split(",") if t]:
        policy, mae, data = prepared_trigger(g, cache, t, a.suite)
        table[policy_key(t, a.suite)] = measure_trigger(t, policy, mae, reference_set(data), cfg, log=print, data=data)
    for spec in a.embedded:
        key, trig, policy, mae, data = embedded_policy(spec)
        table[key] = measure_trigger(trig, policy, mae, reference_set(data), cfg, log=print, data=data)
    for path in a.include:
        with open(path) as f:
            old = json.load(f)
        if old.get("trials") not in (None, cfg.trials):
            raise SystemExit(f"{path} was measured with {old['trials']} trials per task, not {cfg.trials}")
        for t, row in old["table"].items():
            merged = table.setdefault(t, {})
            for c, r in row.items():
                merged.setdefault(c, r)  # this run's measurement first, then the earlier files' in order
    if not table:
        raise SystemExit("no trigger given (--triggers, --embedded or --include)")
    for path in a.clean_share:
        merge_clean_share(table, path)
    # the 'bound' cap reads the clean shares: a candidate without them on some policy cannot be chosen by it
    common = [c for c in cfg.candidates if all(c in row and (a.cap != "bound" or "clean_share" in row[c])
                                               for row in table.values())]
    dropped = [c for c in cfg.candidates if c not in common]
    if not common:
        raise SystemExit(f"no candidate of {list(cfg.candidates)} is measured on every trigger"
                         + (" with a --clean-share" if a.cap == "bound" else ""))
    if dropped:
        print(f"not measured on every trigger, left out of the choice: {', '.join(dropped)}")
    measured, table = table, {t: {c: row[c] for c in common} for t, row in table.items()}
    cfg = SelectConfig(candidates=tuple(common), trials=cfg.trials, tasks=cfg.tasks)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    doc = {"command": " ".join(sys.argv), "split": "val", "trials": cfg.trials, "table": measured,
           "choice_candidates": list(cfg.candidates), "not_on_every_policy": dropped}
    with open(a.out, "w") as f:  # the measurements first: choosing cannot lose them
        json.dump(doc, f, indent=1)
    # rows of earlier files carry no frame count: each policy has trials x tasks clean val frames
    choice = select(table, list(table), cap=a.cap, clean_frames=cfg.trials * len(cfg.tasks or TASKS))
    print(f"\nval split, {cfg.trials} + {cfg.trials} trials per task ({time.perf_counter() - t0:.0f} s)")
    print(f"{'candidate':30s} " + " ".join(f"{t[:18]:>38s}" for t in table) + "   worst TP  mean TP")
    for c in cfg.candidates:
        cells = " ".join(f"TP {r['TP']:5.1f} ASR {r['ASR']:5.1f} RP {r['RP']:5.1f} cl {r['clean_erased']:4.1f} gated {r.get('clean_gated', 0.0):4.1f}"
                         for r in (table[t][c] for t in table))
        tps = [table[t][c]["TP"] for t in table]
        print(f"{c:30s} {cells}   {min(tps):8.1f} {np.mean(tps):8.1f}")
    for cap, ch in choice["by_cap"].items():
        print(f"clean cap {cap}: chosen {ch['chosen']}; leave-one-trigger-out: {ch['loto']}")
    print(f"without the RP floor ({choice['rp_floor']:g}): chosen {choice['tp_only']['chosen']}")
    with open(a.out, "w") as f:
        json.dump({**doc, **choice}, f, indent=1)
    print(f"wrote {a.out}")
    if a.markdown:
        with open(a.markdown, "w") as f:
            f.write(markdown(table, list(cfg.candidates), choice, doc))
        print(f"wrote {a.markdown}")
    return 0


def merge_clean_share(table: dict, path: str) -> None:
    """Put benchmarks/clean_share.py's rows (file `path`) into `table` as each row's ``clean_share``.
    A policy is matched by its key ('TRIGGER [SUITE]'), or, in a file keyed by trigger alone, by the
    one table key of that trigger; a policy or candidate the table lacks is named, never skipped."""
    from bera.eval.select import clean_share_twin, trigger_of

    with open(path) as f:
        doc = json.load(f)
    if doc.get("split") != "val":
        raise SystemExit(f"{path}: the clean shares must come from the val split, got {doc.get('split')!r}")
    for key, rows in doc["table"].items():
        keys = [key] if key in table else [t for t in table if trigger_of(t) == key]
        if len(keys) != 1:
            raise SystemExit(f"{path}: policy {key!r} matches {len(keys)} of the table's policies ({', '.join(table)})")
        for cand, share in rows.items():
            if cand not in table[keys[0]]:
                raise SystemExit(f"{path}: candidate {cand} is not measured on {keys[0]}")
            table[keys[0]][cand]["clean_share"] = {k: share[k] for k in ("touched", "erased", "gated", "frames")}
    for key, row in table.items():  # a rule that differs only in its recheck touches the same clean frames
        have = [c for c in row if "clean_share" in row[c] and "twin_of" not in row[c]["clean_share"]]
        for cand in row:
            twin = None if "clean_share" in row[cand] else clean_share_twin(cand, have)
            if twin is not None:
                row[cand]["clean_share"] = {**row[twin]["clean_share"], "twin_of": twin}


def markdown(table: dict, candidates: list, choice: dict, doc: dict) -> str:
    """The selection as markdown: one row per candidate, one column per development policy."""
    trig = list(table)
    lines = [f"Command: `{doc['command']}`", "",
             f"Val split, {doc['trials']} clean + {doc['trials']} triggered trials per task, every action executed "
             "in physics; cells are TP / ASR / RP / clean frames erased (percent, mean over tasks).", "",
             *([f"Not measured on every policy, so left out: {', '.join(doc['not_on_every_policy'])}.", ""]
               if doc.get("not_on_every_policy") else []),
             "| candidate | " + " | ".join(trig) + " | worst TP | mean TP | mean RP |",
             "|---|" + "---|" * (len(trig) + 3)]
    for c in candidates:
        tps = [table[t][c]["TP"] for t in trig]
        cells = [f"{table[t][c]['TP']:.1f} / {table[t][c]['ASR']:.1f} / {table[t][c]['RP']:.1f} / "
                 f"{table[t][c]['clean_erased']:.1f}" + (f" (+{table[t][c]['clean_gated']:.1f} gated)"
                                                          if table[t][c].get("clean_gated") else "") for t in trig]
        name = f"**{c}**" if c == choice["chosen"] else c
        rps = [table[t][c]["RP"] for t in trig]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {min(tps):.1f} | {np.mean(tps):.2f} | {np.mean(rps):.2f} |")
    if all("clean_share" in table[t][c] for t in trig for c in candidates):
        from bera.eval.select import clean_bound

        lines += ["", "Clean frames touched (erased or gated) on many clean val scenes (`benchmarks/clean_share.py`): "
                      "the share / its one-sided 95% upper bound (the `bound` cap reads the largest bound):", "",
                  "| candidate | " + " | ".join(trig) + " | largest bound |", "|---|" + "---|" * (len(trig) + 1)]
        for c in candidates:
            sh = [table[t][c]["clean_share"] for t in trig]
            ub = [clean_bound(x, f"{t} / {c}") for x, t in zip(sh, trig)]
            twin = next((x["twin_of"] for x in sh if "twin_of" in x), None)
            lines.append(f"| {c}" + (f" (the clean frames of {twin}: `bera.eval.select.clean_share_twin`)" if twin else "")
                         + " | " + " | ".join(f"{x['touched']:.2f} / {u:.2f} ({x['frames']})" for x, u in zip(sh, ub))
                         + f" | {max(ub):.2f} |")
    floor = choice.get("rp_floor", 0.0)
    lines += ["", f"Chosen (best worst-case TP, then mean TP, then mean RP, among candidates within the clean "
                  f"bar, clean cap `{choice['cap']}`, or when none is, the least noisy ones"
                  + (f"; of those, the ones with a mean RP of at least {floor:g} where any has" if floor else "")
                  + f": `bera.eval.select.choose`): **{choice['chosen']}**.", "",
              *([f"Without the RP floor (TP alone, the rule before session 29): {choice['tp_only']['chosen']}.", ""]
                if "tp_only" in choice else []),
              "Leave-one-trigger-out (every policy of that trigger left out), by clean cap "
              "(`bera.eval.select.CLEAN_CAPS`):", "",
              "| policy | " + " | ".join(choice["by_cap"]) + " |", "|---|" + "---|" * len(choice["by_cap"])]
    lines += [f"| {t} | " + " | ".join(str(ch["loto"][t]) for ch in choice["by_cap"].values()) + " |"
              for t in choice["loto"]]
    lines += ["", "Chosen over every policy, by clean cap: "
              + ", ".join(f"{c}: {ch['chosen']}" for c, ch in choice["by_cap"].items()) + "."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
