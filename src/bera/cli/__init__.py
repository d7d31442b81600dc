"""The ``bera`` command line: one entry point, one sub-command per job.

    bera sim list                       arms, tasks and triggers
    bera sim render --out scene.png     draw one scene (optionally with its trigger mask)
    bera data generate --out data.h5    render demonstrations, optionally poisoned
    bera data info data.h5              summarize a dataset
    bera train --data data.h5 --out runs/policy     train (or fine-tune) the reference policy
    bera eval --policy runs/policy [--json out.json]  the CP / ASR / TP / RP protocol (one-shot; --control closed-loop)
    bera bench --suite quick            every table and figure as one cached job graph
    bera serve --policy DIR             an HTTP policy server with a defense in front (bera.serve)
    bera sim rollout --server URL       the simulated arm driven through that server
    bera report runs/bench/quick        report.md, results.json and figures of a bench run
    bera demo                           the end-to-end demo on the default settings

Bad arguments end with ``error: ...`` naming the bad value and exit status 2; nothing is written.
"""

from __future__ import annotations

import sys

from bera.cli.parser import build_parser

__all__ = ["build_parser", "main"]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

