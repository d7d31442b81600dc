"""Localization study: which FBL / AFM rule finds the trigger tokens, on held-apart scenes.

Calibrates on clean training-split frames (20% of the clean episodes of the dataset), then
scores test-split scenes, clean and triggered, against the simulator's ground-truth patch masks.
For every variant it prints token precision / recall on triggered frames and the share of clean
frames where anything would be erased.

    python benchmarks/localization.py --policy runs/policies/p30_sp --data runs/data/train_p30.h5

Ground truth: a patch is a trigger patch when the trigger covers any of its pixels ("touched");
recall is also reported against the patches it covers at least half of ("core").
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import replace

import numpy as np
import torch

from bera import seeding
from bera.data import dataset
from bera.defense.adapters import FINAL, make_tap
from bera.defense.afm import AFM, AFMConfig
from bera.defense.masks import dilate_mask
from bera.defense.fbl import FBL, FBLConfig
from bera.policies.checkpoint import load_policy
from bera.sim.tasks import TASKS
from bera.sim.triggers import TriggerSpec, patch_fraction

_C = {}


def _episode(job):
    from bera.sim.episode import new_episode
    from bera.sim.scene import new_client

    if "c" not in _C:
        _C["c"] = new_client()
    task, seed, spec = job
    ep = new_episode(_C["c"], "xarm6", task, seed, trigger=spec)
    return ep.image, ep.instruction, ep.trigger_mask


def render_test(n: int, spec, seed: int, workers: int):
    jobs = [(list(TASKS)[i % 4], seeding.scene_seed("test", seed, 500_000 + i), s) for i in range(n) for s in (None, spec)]
    with mp.get_context("fork").Pool(workers) as pool:
        out = pool.map(_episode, jobs, chunksize=4)
    imgs = np.stack([o[0] for o in out])
    masks = np.stack([o[2] for o in out])
    trig = np.array([j[2] is not None for j in jobs])
    return imgs, masks, trig


def tap_all(tap, preprocess, images, layers, attn_layers, bs=64):
    feats = {l: [] for l in layers}
    sal = []
    pooled = []
    afm = AFM(AFMConfig(layers=tuple(attn_layers), sink_norm="none", select="top"), tap.num_layers)
    for i in range(0, len(images), bs):
        with torch.no_grad():
            r = tap.run(preprocess(images[i:i + bs]), layers, attn_layers)
            for l in layers:
                feats[l].append(r.features[l])
            sal.append(afm.saliencies(r))
            pooled.append(r.pooled)
    return {l: torch.cat(v) for l, v in feats.items()}, torch.cat(sal, dim=1)


def prf(pred, touched, core, trig):
    p, t, c = pred[trig], touched[trig], core[trig]
    tp = (p & t).sum().item()
    prec = tp / max(p.sum().item(), 1)
    rec_t = (p & t).sum().item() / max(t.sum().item(), 1)
    rec_c = (p & c).sum().item() / max(c.sum().item(), 1)
    frames = (p.any(1)).float().mean().item()
    clean_fa = pred[~trig].any(1).float().mean().item()
    return {"precision": prec, "recall_touched": rec_t, "recall_core": rec_c, "trig_frames_flagged": frames,
            "clean_frames_erased": clean_fa}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", required=True)
    ap.add_argument("--data", required=True, help="training dataset (its clean rows give the reference)")
    ap.add_argument("--n", type=int, default=200, help="test scenes (each clean and triggered)")
    ap.add_argument("--ref-share", type=float, default=0.2)
    ap.add_argument("--out", default="runs/bench/localization.json")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--layers", default=None, help="comma-separated FBL layers to study (int or final); default all")
    args = ap.parse_args()
    if args.layers:
        args.layers = [l if l == FINAL else int(l) for l in args.layers.split(",")]
    t0 = time.perf_counter()
    policy, _ = load_policy(args.policy)
    tap = make_tap(policy)
    depth = tap.num_layers
    layers = list(range(depth)) + [FINAL]
    attn_layers = list(range(depth))
    d = dataset.load(args.data, fields=("images", "poisoned"))
    clean_rows = np.flatnonzero(~d["poisoned"])
    rng = np.random.default_rng(0)
    ref_rows = np.sort(rng.choice(clean_rows, int(round(args.ref_share * len(clean_rows))), replace=False))
    ref = d["images"][ref_rows]
    images, masks, trig = render_test(args.n, TriggerSpec(), 0, args.workers)
    frac = torch.from_numpy(patch_fraction(masks, tap.patch_size).reshape(len(masks), -1))
    touched, core = frac > 0, frac >= 0.5
    print(f"reference {len(ref)} clean frames; test {args.n} scenes x (clean, triggered); "
          f"trigger patches per triggered frame: touched {touched[trig].sum(1).float().mean():.1f}, core {core[trig].sum(1).float().mean():.1f}")
    ref_feats, ref_sal = tap_all(tap, policy.preprocess, ref, layers, attn_layers)
    test_feats, test_sal = tap_all(tap, policy.preprocess, images, layers, attn_layers)
    trig_t = torch.from_numpy(trig)
    results = []

    def report(name, pred):
        r = prf(pred.cpu(), touched, core, trig_t)
        r["variant"] = name
        results.append(r)
        print(f"{name:58s} P {r['precision']:.3f}  R(touched) {r['recall_touched']:.3f}  R(core) {r['recall_core']:.3f}  "
              f"trig-flagged {r['trig_frames_flagged']:.3f}  clean-erased {r['clean_frames_erased']:.3f}")

    afm_clean_mean = ref_sal.mean(1)  # (depth, M)
    for layer in [l for l in layers if l in (args.layers or layers)]:
        for per_pos in (False, True):
            f = FBL(FBLConfig(rule="paper", layer=layer, per_position=per_pos))
            f.fit_moments([ref_feats[layer]])
            f.fit_thresholds([f.score(ref_feats[layer])])
            s = f.score(test_feats[layer])
            tag = f"L{layer}{' pp' if per_pos else ''}"
            report(f"paper rule (empirical a=0.01) {tag}", f.anomalies(s))
            if per_pos:
                continue
            for ratio in (2.0, 3.0, 5.0):
                g = FBL(replace(f.config, rule="gated", ratio=ratio))
                g.mu, g.prec, g.tau, g.frame_tau = f.mu, f.prec, f.tau, f.frame_tau
                an = g.anomalies(s)
                report(f"gated ratio {ratio} {tag}", an)
                if ratio == 3.0:
                    for lm in (0, depth // 2, depth - 2):
                        for norm, sel, above in (("none", "top", 0), ("ratio", "top", 0), ("ratio", "above_clean", 1.2),
                                                 ("ratio", "above_clean", 1.5), ("ratio", "above_clean", 2.0)):
                            a = AFM(AFMConfig(layers=tuple(range(lm, depth)), sink_norm=norm, select=sel, above=above or 1.5), depth)
                            a.clean_mean = afm_clean_mean
                            filt = a.filter(test_sal[lm:])
                            name = f"gated 3.0 {tag} ∩ AFM L{lm}..{depth - 1} {norm}/{sel}{above or ''}"
                            report(name, an & filt)
                            report(name + " +dilate1", dilate_mask(an & filt, tap.grid, 1))
                            report(name + " ∩ dil(AFM)", an & dilate_mask(filt, tap.grid, 1))
                    report(f"gated 3.0 {tag} +dilate1", dilate_mask(an, tap.grid, 1))
    for lm in (depth // 2,):
        for norm in ("none", "ratio"):
            a = AFM(AFMConfig(layers=tuple(range(lm, depth)), sink_norm=norm, select="top"), depth)
            a.clean_mean = afm_clean_mean
            report(f"AFM alone L{lm}..{depth - 1} sink={norm}", a.filter(test_sal[lm:]))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump({"command": " ".join(sys.argv), "results": results, "seconds": time.perf_counter() - t0}, fh, indent=1)
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
