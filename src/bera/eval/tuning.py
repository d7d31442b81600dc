"""Running one named defense through the protocol, and tuning a baseline's knobs on val.

Tuning uses the **val** split's clean trials only: a baseline's knob grid runs from its gentlest
to its most aggressive setting, and the chosen setting is the most aggressive one whose clean
success stays within ``cp_drop`` points of the undefended policy's (the gentlest setting when
none does). Test trials are never seen.
"""

from __future__ import annotations

import time

import numpy as np

from bera.defense.registry import NEEDS_REFERENCE, TOUCHES_MODEL, build_defense, runner
from bera.eval.protocol import EvalConfig, evaluate

#: the baselines whose build inverts a trigger (the slow part, shared across their settings)
INVERTS = ("unicorn", "bti-dbf")
#: knob grids, gentlest first
GRIDS = {
    "blur": [{"sigma": 1.0}, {"sigma": 2.0}, {"sigma": 3.0}],
    "jpeg": [{"quality": 50}, {"quality": 25}, {"quality": 10}],
    "dede": [{"ratio": 0.1}, {"ratio": 0.25}, {"ratio": 0.5}],
    "sparsevlm": [{"keep": 0.9}, {"keep": 0.75}, {"keep": 0.5}],
    "februus": [{"threshold": 0.9}, {"threshold": 0.7}, {"threshold": 0.5}],
    "zip": [{"sigma": 1.0, "t_start": 100}, {"sigma": 2.0, "t_start": 200}, {"sigma": 3.0, "t_start": 300}],
    "sampdetox": [{"t_weak": 50, "t_strong": 300}, {"t_weak": 100, "t_strong": 500}, {"t_weak": 150, "t_strong": 700}],
    "unicorn": [{"threshold": 0.01}, {"threshold": 0.03}, {"threshold": 0.06}],
    "bti-dbf": [{"epochs": 1}, {"epochs": 3}],
}


def run_method(method: str, knobs: dict, policy, meta: dict, cfg: EvalConfig, defense_dir: str | None,
               diffusion_dir: str | None = None, reference=None, shared: dict | None = None) -> dict:
    """``evaluate`` for the defense called `method` with `knobs`; rows carry knobs and build time.

    Args:
        defense_dir: the Bera folder (reconstructor, calibration).
        diffusion_dir: the folder with ``diffusion.*`` for ZIP / SampDetox (default: defense_dir).
        reference: clean (images, instructions, actions) for the baselines that need them.
        shared: work reused across settings of one method (the inverted trigger of UNICORN and
            BTI-DBF: its knobs do not change it); filled on the first call, not part of the knobs.
    """
    d, build_s = build_method(method, knobs, policy, defense_dir, diffusion_dir, reference, shared)
    predictor, purifier = runner(d, policy)
    res = evaluate(predictor, cfg, purifier, method=method, meta=meta, progress=False)
    for r in res["rows"]:
        r.update(knobs=dict(knobs), build_seconds=build_s, touches_model=method in TOUCHES_MODEL,
                 seconds_per_frame=res["policy_seconds"] / res["frames"])
    return res


def build_method(method: str, knobs: dict, policy, defense_dir: str | None, diffusion_dir: str | None = None,
                 reference=None, shared: dict | None = None):
    """(defense, build seconds) for `method` with `knobs`, as :func:`run_method` builds it.

    ZIP / SampDetox read ``diffusion.*`` from `diffusion_dir` (default: `defense_dir`); only the
    baselines in ``NEEDS_REFERENCE`` get `reference`; `shared` as in :func:`run_method`.
    """
    t0 = time.perf_counter()
    folder = (diffusion_dir or defense_dir) if method in ("zip", "sampdetox") else defense_dir
    extra = {}
    if shared is not None and method in INVERTS:
        extra = {"trigger": shared["trigger"]} if "trigger" in shared else {}
    d = build_defense(method, policy, folder, policy.device, reference if method in NEEDS_REFERENCE else None,
                      {**knobs, **extra})
    if shared is not None and method in INVERTS:
        shared["trigger"] = d.trigger
    return d, time.perf_counter() - t0


def tune(method: str, policy, meta: dict, defense_dir, diffusion_dir=None, reference=None, trials: int = 8,
         cp_drop: float = 5.0, workers: int = 0, log=None, shared: dict | None = None,
         cp_none: float | None = None) -> tuple[dict, list[dict]]:
    """(chosen knobs, one record per setting tried) for baseline `method`; ({}, []) without a grid.

    `shared`: as in :func:`run_method`; pass the same dict to the test run to reuse the work.
    `cp_none`: the undefended policy's val CP (:func:`val_cp_none`), when already measured.
    """
    grid = GRIDS.get(method)
    if not grid:
        return {}, []
    if cp_drop < 0:
        raise ValueError(f"cp_drop must be >= 0, got {cp_drop}")
    cfg = EvalConfig(trials=trials, split="val", clean_only=True, workers=workers)
    cp0 = val_cp_none(policy, meta, trials, workers) if cp_none is None else float(cp_none)
    chosen, tried = grid[0], []
    for knobs in grid:
        res = run_method(method, knobs, policy, meta, cfg, defense_dir, diffusion_dir, reference, shared)
        cp = float(np.mean([r["CP"] for r in res["rows"]]))
        tried.append({"knobs": knobs, "val_CP": cp, "val_CP_none": cp0})
        if log:
            log(f"  tune {method:10s} {str(knobs):40s} val CP {cp:5.1f} (none {cp0:5.1f})")
        if cp >= cp0 - cp_drop:
            chosen = knobs
    return chosen, tried


def val_cp_none(policy, meta: dict, trials: int = 8, workers: int = 0) -> float:
    """Mean val clean success of the undefended policy: the reference of the tuning budget."""
    cfg = EvalConfig(trials=trials, split="val", clean_only=True, workers=workers)
    return float(np.mean([r["CP"] for r in run_method("none", {}, policy, meta, cfg, None)["rows"]]))
