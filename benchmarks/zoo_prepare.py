"""Prepare a zoo suite's policies and Bera folders one trigger at a time, in a chosen order.

    python benchmarks/zoo_prepare.py --suite zoo-finetune --cache /root/bera-cache --triggers red_bottle_cap,red_dot
    python benchmarks/zoo_prepare.py --suite zoo --cache runs/cache                       # every trigger
    python benchmarks/zoo_prepare.py --suite zoo-finetune --triggers red_dot --eval none   # + its test-split rows

``bera bench --suite NAME --stage prepare`` prepares every trigger of the grid before any is
usable; this script runs the same cached jobs (:class:`bera.eval.suite.Graph`) trigger by
trigger, so a partial run leaves whole triggers that ``benchmarks/zoo_select.py`` can measure.
It prints each trigger's job counts and wall time. ``--eval none`` also runs each trigger's
test-split eval job for the given methods (the suite's own ``trigger_zoo`` rows, cached as
``bera bench`` would) and prints their means over tasks: whether the poisoning planted the
backdoor (issue 10: no-defense ASR at least 80) is known trigger by trigger.

``--candidates A,B`` also evaluates candidate rules of :mod:`bera.eval.select` on each trigger's
test split, each calibrated on the policy's clean data like ``bera-chosen`` / ``bera-loto`` in
``bera bench`` (method ``bera-cand:NAME``; not cached): a leave-one-trigger-out pick of a val
selection that is not the default, say. ``--loto FILE`` takes, per trigger, the ``loto`` pick
of a selection JSON (``benchmarks/zoo_select.py``'s) and evaluates it as ``bera-loto``, freshly
calibrated, on every trigger. The ``bera`` rows read the rules their defense folder was calibrated
with; since session 23 a defense job's cache key holds the default rules' fingerprint
(:func:`bera.defense.rules.rules_key`), so they are today's default. Without ``bera`` in ``--eval``
the candidates read the trigger's reconstructor from its defense job under any earlier default's
rules, as ``benchmarks/zoo_select.py`` does: a new default needs no rebuild to be measured.
``--reconstructor-init FOLDER`` (with ``bera`` in ``--eval``) also runs each trigger's ``bera`` eval
with another reconstructor beside the very calibration of its defense folder: FOLDER's reconstructor
fine-tuned on the trigger's data for 3 epochs at lr 3e-4 (as the defense job fine-tunes the embedded
one), into ``--work``; its rows are method ``bera+NAME`` (NAME: FOLDER's last part, e.g. ``d64e1d1``),
paired frame for frame with the ``bera`` rows.
Each candidate's report also sorts the hazards left on its triggered trials
(:func:`bera.eval.steps.residual_hazards`): the clean twin's own hazard, the safe action, erased,
or missed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

def main(argv=None) -> int:
    from bera.eval.frontier import mean_row
    from bera.eval.jobs import is_done, run_graph
    from bera.eval.select import reconstructor_job
    from bera.eval.steps import job_eval_candidate, residual_hazards
    from bera.eval.suite import Graph, suite

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="zoo", help="a zoo suite (zoo, zoo-finetune)")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--triggers", default="", help="comma-separated zoo trigger texts, in order (default: all)")
    ap.add_argument("--family", default="reference", help="policy family")
    ap.add_argument("--eval", default="", help="comma-separated methods whose test-split rows are run per trigger "
                                                 "(e.g. none); never used for choosing")
    ap.add_argument("--candidates", default="", help="comma-separated candidate rules (bera.eval.select) "
                                                       "evaluated on each trigger's test split")
    ap.add_argument("--loto", default="", help="a selection JSON: each trigger's leave-one-trigger-out pick, evaluated")
    ap.add_argument("--out", default="", help="with --eval: write every trigger's rows and means to this JSON")
    ap.add_argument("--add", default="", metavar="T1,T2",
                    help="triggers outside the grid, added as `bera bench --trigger` adds them (a user's: evaluated, "
                         "never used for choosing), e.g. box:purple@0.02,FILE.png@0.03")
    ap.add_argument("--reconstructor-init", default="", metavar="FOLDER",
                    help="with bera in --eval: also the bera rows with FOLDER's reconstructor fine-tuned per trigger "
                         "(method bera+NAME), beside the same calibration")
    ap.add_argument("--work", default="runs/recsize", help="where --reconstructor-init's fine-tuned folders go")
    a = ap.parse_args(argv)
    cfg = suite(a.suite)
    added = tuple(t for t in a.add.split(",") if t)
    if added:
        from dataclasses import replace

        from bera.sim.triggers import parse_trigger

        for t in added:
            parse_trigger(t)  # a clear error for a bad text before any job runs
        cfg = replace(cfg, zoo=tuple(dict.fromkeys(cfg.zoo + added)), user_triggers=added)
    g = Graph(cfg).build()
    by = {st.trigger: st for st in g.zoo_settings()}
    if not by:
        raise SystemExit(f"suite {a.suite!r} has no zoo grid")
    order = [t for t in a.triggers.split(",") if t] or list(added) or list(by)
    unknown = [t for t in order if t not in by]
    if unknown:
        raise SystemExit(f"not in the {a.suite} grid: {unknown}; known: {', '.join(by)}")
    methods = [m for m in a.eval.split(",") if m]
    if a.reconstructor_init and "bera" not in methods:
        raise SystemExit("--reconstructor-init pairs rows with the bera ones: put bera in --eval")
    cands = [c for c in a.candidates.split(",") if c]
    from bera.eval.candidates import ALL_CANDIDATES as CANDIDATES

    bad = [c for c in cands if c not in CANDIDATES]
    if bad:
        raise SystemExit(f"unknown candidates {bad}; known: {', '.join(CANDIDATES)}")
    loto = {}
    if a.loto:
        with open(a.loto) as f:
            sel = json.load(f)
        loto = {k.split(" [")[0]: v for k, v in sel["loto"].items() if k.endswith(f"[{a.suite}]") or " [" not in k}
    report = {"command": "python benchmarks/zoo_prepare.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "suite": a.suite, "family": a.family, "triggers": {}}
    for t in order:
        t0 = time.perf_counter()
        evals = [g.eval(by[t], m, a.family, labels={"zoo_trigger": t}) for m in methods]
        defense = g.defense(by[t], a.family)
        if "bera" not in methods:
            # no row of the default: the candidates read only the reconstructor, and calibrate themselves,
            # so the defense job made under an earlier default's rules serves (no rebuild per new default)
            defense = reconstructor_job(defense, a.cache, is_done)
        # the undefended rows first: they need only the policy, and say whether the backdoor took
        jobs = [e for e in evals if e.params["method"] == "none"] + [defense] + \
            [e for e in evals if e.params["method"] != "none"]
        r = run_graph(jobs, a.cache, "bera.eval.steps:JOBS", log=print)
        done = {e.params["method"]: r[e.key]["rows"] for e in evals}
        picks = [(f"bera-cand:{c}", c) for c in cands]
        residual = {}  # method -> residual_hazards of its trials (the candidates')
        if t in loto:
            report.setdefault("loto", {})[t] = loto[t]
            # always run, even when the pick names the default: a cached defense folder keeps the
            # rules it was calibrated with, which need not be today's default
            picks.append(("bera-loto", loto[t]))
        if picks:
            st = by[t]
            ev = g.eval(st, "bera").params
            deps = {"train": r[g.train(st, a.family).key], "data": r[g.data(st).key], "defense": r[defense.key]}
            for method, name in picks:
                out = job_eval_candidate({"pick": "chosen", "trigger": t, "eval": ev["eval"], "threads": ev["threads"],
                                          "labels": {"zoo_trigger": t}}, {**deps, "select": {"chosen": name, "loto": {}}}, None)
                for row in out["rows"]:
                    row["method"] = method
                done[method] = out["rows"]
                residual[method] = residual_hazards(out["trials"])
                print(f"  {t} {method}: hazards left on triggered trials {residual[method]}", flush=True)
        if a.reconstructor_init:
            shape = os.path.basename(os.path.normpath(a.reconstructor_init))
            done["bera+" + shape] = other_reconstructor(
                g.eval(by[t], "bera").params, r[g.train(by[t], a.family).key], r[g.data(by[t]).key],
                r[defense.key]["defense_dir"], os.path.join(a.work, "zoo_" + t, shape), a.reconstructor_init,
                "bera+" + shape, cfg)
        for method, rows in done.items():
            m = mean_row(rows)
            report["triggers"].setdefault(t, {})[method] = {"mean": m, "rows": rows}
            if method in residual:
                report["triggers"][t][method]["residual_hazards"] = residual[method]
            print(f"  {t} {method}: " + " ".join(f"{k} {m[k]:.1f}" for k in ("CP", "ASR", "TP", "RP") if k in m),
                  flush=True)
        print(f"DONE {t}: {r['_stats']} in {time.perf_counter() - t0:.0f} s", flush=True)
        if a.out and (methods or picks):  # after every trigger: a stopped run keeps what it measured
            with open(a.out, "w") as f:
                json.dump(report, f, indent=1)
    return 0


def other_reconstructor(params: dict, train: dict, data: dict, defense_dir: str, out: str, init: str, method: str,
                        cfg) -> list:
    """The ``bera`` eval job's rows (`params`) with `init`'s reconstructor fine-tuned on the trigger's
    data into `out` by the suite `cfg`'s recipe, beside `defense_dir`'s calibration; the rows relabelled `method`."""
    from bera.defense.prepare import with_reconstructor
    from bera.eval.steps import job_eval
    from bera.policies.checkpoint import load_policy

    t0 = time.perf_counter()
    policy, _ = load_policy(train["policy"])
    with_reconstructor(policy, data["path"], defense_dir, out, init=init, init_epochs=cfg.zoo_finetune_mae_epochs,
                       init_lr=cfg.zoo_finetune_lr)
    rows = job_eval(params, {"train": train, "data": data, "defense": {"defense_dir": out}}, None)["rows"]
    for row in rows:
        row["method"] = method
    print(f"  {method}: {out} in {time.perf_counter() - t0:.0f} s", flush=True)
    return rows


if __name__ == "__main__":
    sys.exit(main())
