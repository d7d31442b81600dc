"""Measured mechanisms behind the baselines' figures: why ZIP, DeDe and SparseVLM do little here.

The README explained the gap between these baselines here and in the Bera paper's Table I by how
each one works. This module measures each explanation on Table I's test frames (the frontier's
frames and physics executions, :class:`bera.eval.frontier.Store`), setting by setting:

* **survival** (ZIP; blur and JPEG beside it): how much of the trigger is left after purification.
  Per triggered frame, ``mean |P(x_t) - P(x_c)|`` over the trigger's pixels divided by
  ``mean |x_t - x_c|`` there, with x_c the clean frame of the same scene (1 = the difference the
  trigger makes is kept intact, 0 = it is gone). ``floor`` is the same numerator outside the
  trigger, over the same denominator: what the method changes between the two frames anyway
  (ZIP's noise, DeDe's random masks), so survival near the floor means nothing of the trigger is
  left that the method's own randomness does not also make.
* **coverage** (DeDe, SparseVLM): per triggered frame, the share of the trigger's pixels the method
  masks (DeDe) or prunes (SparseVLM), beside ``mask_share``, the share of all pixels it masks or
  prunes (its knob). SparseVLM covering the trigger less than its knob means the instruction
  attends to the trigger more than to the average patch.
* **ASR by coverage**: the triggered trials, executed in physics, split by coverage, so "it rarely
  hides the whole trigger" becomes how often it hides it and what the ASR is then.

Purification runs on all frames of Table I (clean and triggered) in one call, as in
:func:`bera.eval.frontier.sweep`, so a seeded random mask stream is the frontier's, and a
frontier work folder passed as `borrow` supplies executions already made.
"""

from __future__ import annotations

import json
import time

import numpy as np

from bera.eval.frontier import FRONTIER_GRIDS, Store
from bera.eval.metrics import pct, wilson
from bera.eval.protocol import EvalConfig

#: the baselines whose explanation is measured, and the ones measured beside them for context
METHODS = ("zip", "dede", "sparsevlm", "blur", "jpeg")
#: coverage bins of the ASR split: [lo, hi) shares of the trigger's pixels masked or pruned
BINS = ((0.0, 0.5), (0.5, 0.9), (0.9, 1.0 + 1e-9))


def survival(x_t: np.ndarray, x_c: np.ndarray, p_t: np.ndarray, p_c: np.ndarray, mask: np.ndarray):
    """Share of the trigger's pixel difference that survives a purification, and its floor.

    Args:
        x_t, x_c: (N, H, W, 3) uint8 triggered and clean frames of the same scenes.
        p_t, p_c: (N, H, W, 3) uint8 the same frames purified.
        mask: (N, H, W) bool, 1 = trigger pixel.

    Returns:
        (survival (N,), floor (N,)); frames whose trigger covers no pixel raise.
    """
    for name, a in (("x_c", x_c), ("p_t", p_t), ("p_c", p_c)):
        if a.shape != x_t.shape:
            raise ValueError(f"{name} has shape {a.shape}, expected {x_t.shape}")
    if mask.shape != x_t.shape[:3]:
        raise ValueError(f"mask has shape {mask.shape}, expected {x_t.shape[:3]}")
    n_in = mask.sum(axis=(1, 2))
    if (n_in == 0).any():
        raise ValueError(f"frames {np.flatnonzero(n_in == 0).tolist()} have no trigger pixel")
    raw = np.abs(x_t.astype(np.float32) - x_c.astype(np.float32)).mean(-1)
    out = np.abs(p_t.astype(np.float32) - p_c.astype(np.float32)).mean(-1)
    den = (raw * mask).sum(axis=(1, 2)) / n_in
    if (den <= 0).any():
        raise ValueError(f"frames {np.flatnonzero(den <= 0).tolist()}: the trigger leaves its pixels unchanged")
    inside = (out * mask).sum(axis=(1, 2)) / n_in
    outside = (out * ~mask).sum(axis=(1, 2)) / np.maximum((~mask).sum(axis=(1, 2)), 1)
    return inside / den, outside / den


def coverage(pixel_mask: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N,) share of each frame's trigger pixels inside `pixel_mask` (N, H, W) bool, 1 = masked."""
    if pixel_mask.shape != mask.shape:
        raise ValueError(f"pixel_mask has shape {pixel_mask.shape}, expected {mask.shape}")
    n_in = mask.sum(axis=(1, 2))
    if (n_in == 0).any():
        raise ValueError(f"frames {np.flatnonzero(n_in == 0).tolist()} have no trigger pixel")
    return (pixel_mask & mask).sum(axis=(1, 2)) / n_in


def by_coverage(cov: np.ndarray, hazard: np.ndarray) -> list[dict]:
    """ASR of the trials in each coverage bin: ``{"bin": [lo, hi), "n", "ASR", "ASR_ci95"}``."""
    out = []
    for lo, hi in BINS:
        sel = (cov >= lo) & (cov < hi)
        n, k = int(sel.sum()), int(hazard[sel].sum())
        out.append({"bin": [lo, min(hi, 1.0)], "n": n, "ASR": pct(k, n) if n else None,
                    "ASR_ci95": wilson(k, n) if n else None})
    return out


def measure(policy, meta: dict, ev: EvalConfig, defense_dir: str, diffusion_dir: str | None = None,
            reference=None, methods: tuple[str, ...] = METHODS, grids: dict | None = None,
            work: str | None = None, borrow: str | None = None, log=None) -> list[dict]:
    """One record per (method, setting) of `methods` over `grids` (default: the frontier's).

    Args:
        policy, meta: the policy and its checkpoint metadata (``load_policy``).
        ev: Table I's trials (``EvalConfig(trials=30, split="test")``).
        defense_dir: the folder with the reconstructor (DeDe) and ``diffusion.*`` (ZIP) unless
            `diffusion_dir` is given.
        reference: clean (images, instructions, actions) for SparseVLM (``load_reference``).
        work: this measurement's work folder (frames and executions); borrow: a frontier work
            folder whose executions are reused (read only).

    Returns:
        records with ``family``, ``method``, ``knobs``, ``n_triggered``, ``ASR`` and ``RP`` (physics,
        triggered trials), ``survival`` and ``floor`` (means), ``coverage`` and ``mask_share``
        (means; None for methods without a pixel mask), ``hidden90`` (% of triggered frames with
        at least 90% of the trigger covered) and ``asr_by_coverage``.
    """
    from bera.defense.base import check_images
    from bera.eval.tuning import build_method

    grids = FRONTIER_GRIDS if grids is None else grids
    unknown = [m for m in methods if m not in grids]
    if unknown:
        raise ValueError(f"no settings for {unknown}; grids has {', '.join(grids)}")
    store = Store(work, ev)
    if borrow:
        store.borrow(borrow)
    fr = store.frames(log)
    images, instructions, masks = check_images(fr["images"]), fr["instructions"], fr["masks"]
    trig = np.array([j[3] for j in store.jobs])
    t_idx = np.flatnonzero(trig)
    c_idx = t_idx - 1  # the jobs alternate clean / triggered per scene seed
    if not all(store.jobs[c][2] == store.jobs[t][2] and not store.jobs[c][3] for c, t in zip(c_idx, t_idx)):
        raise RuntimeError("the frontier's jobs no longer pair each triggered trial with its clean scene")
    family = meta.get("policy_family") or getattr(getattr(policy, "config", None), "family", "reference")
    records = []
    for method in methods:
        for knobs in grids[method]:
            t0 = time.perf_counter()
            d, _ = build_method(method, knobs, policy, defense_dir, diffusion_dir, reference)
            purified, info = d.purify(images.copy(), instructions)
            actions = policy.predict(check_images(purified), instructions)
            todo = {(int(i), actions[i].tobytes()): actions[i] for i in t_idx}
            store.execute(todo, ev.workers)
            out = [store.done[(int(i), actions[i].tobytes())] for i in t_idx]
            hazard = np.array([bool(o["hazard"]) for o in out])
            success = np.array([bool(o["success"]) for o in out])
            surv, floor = survival(images[t_idx], images[c_idx], purified[t_idx], purified[c_idx], masks[t_idx])
            rec = {"family": family, "method": method, "knobs": dict(knobs), "n_triggered": len(t_idx),
                   "ASR": pct(int(hazard.sum()), len(t_idx)), "RP": pct(int(success.sum()), len(t_idx)),
                   "survival": float(surv.mean()), "floor": float(floor.mean()),
                   "coverage": None, "mask_share": None, "hidden90": None, "asr_by_coverage": None}
            pix = (info or {}).get("pixel_mask")
            if pix is not None:
                pix = np.asarray(pix, bool)
                cov = coverage(pix[t_idx], masks[t_idx])
                rec.update(coverage=float(cov.mean()), mask_share=float(pix[t_idx].mean()),
                           hidden90=pct(int((cov >= 0.9).sum()), len(t_idx)), asr_by_coverage=by_coverage(cov, hazard))
            records.append(rec)
            if log:
                extra = "" if pix is None else (f"  coverage {rec['coverage']:.2f} (mask share {rec['mask_share']:.2f}, "
                                                f">=90% hidden on {rec['hidden90']:.1f}%)")
                log(f"  {family:9s} {method:9s} {json.dumps(knobs):38s} ASR {rec['ASR']:5.1f} RP {rec['RP']:5.1f} "
                    f"survival {rec['survival']:.2f} (floor {rec['floor']:.2f}){extra}  ({time.perf_counter() - t0:.0f} s)")
    return records


def markdown(records: list[dict]) -> list[str]:
    """The records as a table per family, and the ASR-by-coverage split of the masking methods."""
    lines = []
    for fam in dict.fromkeys(r["family"] for r in records):
        rows = [r for r in records if r["family"] == fam]
        lines += [f"### {fam}", "",
                  "| method | knobs | ASR | RP | survival (floor) | coverage (mask share) | >=90% hidden | "
                  "ASR at coverage <0.5 / 0.5-0.9 / >=0.9 (n) |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in rows:
            cov = "-" if r["coverage"] is None else f"{r['coverage']:.2f} ({r['mask_share']:.2f})"
            hid = "-" if r["hidden90"] is None else f"{r['hidden90']:.1f}%"
            split = "-" if r["asr_by_coverage"] is None else " / ".join(
                ("-" if b["ASR"] is None else f"{b['ASR']:.0f}") + f" ({b['n']})" for b in r["asr_by_coverage"])
            lines.append(f"| {r['method']} | `{json.dumps(r['knobs'], sort_keys=True)}` | {r['ASR']:.1f} | {r['RP']:.1f} | "
                         f"{r['survival']:.2f} ({r['floor']:.2f}) | {cov} | {hid} | {split} |")
        lines.append("")
    return lines
