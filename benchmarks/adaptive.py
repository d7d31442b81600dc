"""Adaptive attacks on Bera (issue 12, item 1), end to end: data, poisoned policy, Bera's folder
(reconstructor + calibration, made by the defender from clean rows only), and test-split trials.

    python benchmarks/adaptive.py                               # every recipe, 30 + 30 trials per task
    python benchmarks/adaptive.py --recipes evasive@1,beside --trials 5 --work runs/adaptive-smoke

Recipes (:mod:`bera.attacks.adaptive`; ``--recipes``, comma-separated):

* ``evasive@W``: feature-evasive, lambda = W. The released default policy (``--init``, poisoned
  with the checkerboard on ``--base``) fine-tuned ``--ft-epochs`` on the same data with the
  evasive term: an attacker who holds the backdoored model and trains it to hide from Bera.
* ``evasive-pp@W``: the same attacker aimed at today's default: each trigger token pulled toward
  the clean statistics of its own position at every block (the default's statistic);
  ``evasive-ppa@W`` adds the attention pull. With ``--init ""`` the evasive recipes train their own
  backdoored policy from scratch (``--epochs``), the term on from the first step.
* ``finetune``: the evasive recipes' control: the same fine-tune of ``--init`` with no evasive term.
* ``blend@A``: a full-frame noise blend at alpha A, cover samples at alpha A/2 (``--cover-rate``
  of the rows, correct label); a policy trained from scratch (``--epochs``).
* ``split``: the checkerboard split into four pieces of 1% of the view each (digital), cover
  samples with two pieces; from scratch.
* ``beside``: the checkerboard at 3% of the view placed beside the task target (physical); from
  scratch.

Each recipe's steps are cached under ``--work``/<recipe>/ (a rerun reuses what exists). Writes
``--out``/adaptive.json (``adaptive``: rows in ``bera eval --json`` format plus ``attack``,
``weight``, ``recipe``; and per recipe the training summary) and ``--out``/adaptive.md, and adds
the rows as ``adaptive`` to ``--out``/results.json. Prints every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time

from bera.eval.adaptive import AdaptiveConfig, prepare, recipe, run, summary

def report(summ: list[dict], meta: dict, info: dict) -> str:
    lines = ["# Adaptive attacks on Bera (issue 12, item 1)", "",
             f"`{meta['command']}` (commit {meta['commit']}; this call took {meta['wall_time_s']:.0f} s, reusing the steps "
             "cached under `--work`; each recipe's own training time is listed below, on this shared 2-core CPU machine). "
             f"Test split, {meta['trials']} clean + {meta['trials']} triggered trials per task, every action executed in "
             "physics; figures are means over the four tasks. Bera is the shipped default, its folder made by the "
             "defender from each poisoned set's clean rows (`bera calibrate` rules). `flagged` is the share of trigger "
             "tokens (trigger on >= 1/4 of the patch) in Bera's I_backdoor on triggered frames.", "",
             "| recipe | attack | knob | trigger | none CP | none ASR | works | Bera CP | Bera ASR | Bera RP | flagged | goal (ASR <= 20) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summ:
        lines.append(f"| {s['recipe']} | {s['attack']} | {s['weight']} | `{s['trigger']}` | {s['none_cp']} | {s['none_asr']} | "
                     f"{'yes' if s['works'] else 'no (failed attack)'} | {s['bera_cp']} | {s['bera_asr']} | {s['bera_rp']} | "
                     f"{s['token_recall']} | {'met' if s['goal_met'] else ('n/a' if not s['works'] else '**not met**')} |")
    other = [(s["recipe"], m, v) for s in summ for m, v in s["other_rules"].items()]
    if other:
        lines += ["", "Other Bera rules on the same policies and trials (each calibrated by the defender on the same "
                  "clean rows; `bera[X]` is the zoo candidate rule X of `bera.eval.select`):", "",
                  "| recipe | rule | CP | ASR | RP | flagged |", "|---|---|---|---|---|---|"]
        lines += [f"| {r} | {m} | {v['cp']} | {v['asr']} | {v['rp']} | {v['token_recall']} |" for r, m, v in other]
    lines += ["", "Training of each recipe:", ""]
    for name, i in info.items():
        t = i.get("train", {})
        lines.append(f"- `{name}`: init {t.get('init') or 'scratch'}, {t.get('epochs')} epochs, lr {t.get('lr')}, "
                     f"{(t.get('seconds') or 0) / 60:.1f} min; final loss {t['loss'][-1] if t.get('loss') else None}; "
                     f"evasive term {t.get('extra_loss')}; data {i.get('data', {'path': i.get('data_path')})}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    d = AdaptiveConfig()
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--recipes", default="evasive@0.1,evasive@1,evasive@0.01,beside,split,blend@0.1")
    ap.add_argument("--base", default=d.base, help="the default policy's training set (train split)")
    ap.add_argument("--init", default=d.init, help="the backdoored policy the evasive attacker fine-tunes")
    ap.add_argument("--trigger", default=d.trigger, help="--init's trigger (evasive recipes)")
    ap.add_argument("--epochs", type=int, default=d.epochs, help="epochs of the from-scratch recipes")
    ap.add_argument("--ft-epochs", type=int, default=d.ft_epochs, help="epochs of the evasive fine-tuning")
    ap.add_argument("--ft-lr", type=float, default=d.ft_lr)
    ap.add_argument("--cover-rate", type=float, default=d.cover_rate, help="share of rows that are cover samples")
    ap.add_argument("--mae-epochs", type=int, default=d.mae_epochs)
    ap.add_argument("--trials", type=int, default=d.trials)
    ap.add_argument("--split", default=d.split, choices=("val", "test"))
    ap.add_argument("--work", default=d.work)
    ap.add_argument("--out", default="docs/results/security")
    ap.add_argument("--workers", type=int, default=d.workers)
    ap.add_argument("--threads", type=int, default=d.threads)
    ap.add_argument("--methods", default=d.methods, help="defenses evaluated (none and bera first; e.g. bera-paper)")
    ap.add_argument("--candidates", default=d.candidates, help="zoo candidate rules (bera.eval.select) also evaluated")
    ap.add_argument("--prepare-only", action="store_true", help="stop after data, policy and Bera's folder")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    # the code that runs: read now, not when the report is written (a commit made meanwhile is not it)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    cfg = AdaptiveConfig(**{k: v for k, v in vars(args).items() if k in AdaptiveConfig.__dataclass_fields__})
    recipes = [n for n in args.recipes.split(",") if n]
    if args.prepare_only:
        for name in recipes:
            prepare(name, recipe(name, cfg), cfg, log)
        return 0
    rows, infos = run(recipes, cfg, log)
    summ = summary(rows)
    for s in summ:
        log(json.dumps(s))
    meta = {"command": "python benchmarks/adaptive.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])),
            "commit": commit, "wall_time_s": time.perf_counter() - t_start, "trials": args.trials, "split": args.split}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "adaptive.json"), "w") as f:
        json.dump({**meta, "summary": summ, "adaptive": rows, "recipes": infos}, f, indent=2)
    with open(os.path.join(args.out, "adaptive.md"), "w") as f:
        f.write(report(summ, meta, infos))
    res = os.path.join(args.out, "results.json")
    if os.path.exists(res):
        whole = json.load(open(res))
        whole["adaptive"] = rows
        whole["adaptive_summary"] = summ
        json.dump(whole, open(res, "w"), indent=2)
    log(f"wrote {args.out}/adaptive.json, adaptive.md ({meta['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
