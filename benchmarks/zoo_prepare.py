"""Prepare a zoo suite's policies and Bera folders one trigger at a time, in a chosen order.

    python benchmarks/zoo_prepare.py --suite zoo-finetune --cache /root/bera-cache --triggers red_bottle_cap,red_dot
    python benchmarks/zoo_prepare.py --suite zoo --cache runs/cache                       # every trigger

``bera bench --suite NAME --stage prepare`` prepares every trigger of the grid before any is
usable; this script runs the same cached jobs (:class:`bera.eval.suite.Graph`) trigger by
trigger, so a partial run leaves whole triggers that ``benchmarks/zoo_select.py`` can measure.
It prints each trigger's job counts and wall time.
"""

from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> int:
    from bera.eval.jobs import run_graph
    from bera.eval.suite import Graph, suite

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="zoo", help="a zoo suite (zoo, zoo-finetune)")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--triggers", default="", help="comma-separated zoo trigger texts, in order (default: all)")
    ap.add_argument("--family", default="reference", help="policy family")
    a = ap.parse_args(argv)
    g = Graph(suite(a.suite)).build()
    by = {st.trigger: st for st in g.zoo_settings()}
    if not by:
        raise SystemExit(f"suite {a.suite!r} has no zoo grid")
    order = [t for t in a.triggers.split(",") if t] or list(by)
    unknown = [t for t in order if t not in by]
    if unknown:
        raise SystemExit(f"not in the {a.suite} grid: {unknown}; known: {', '.join(by)}")
    for t in order:
        t0 = time.perf_counter()
        r = run_graph([g.defense(by[t], a.family)], a.cache, "bera.eval.steps:JOBS", log=print)
        print(f"DONE {t}: {r['_stats']} in {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
