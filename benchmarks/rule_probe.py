"""Probe Bera's localization rules on one poisoned policy: where does its trigger show, and which
rule catches it?

1. Per block: the attention saliency of the token the trigger covers most, against the same
   position in clean frames, and that token's FBL score rank within its frame (from the
   defense folder's calibration).
2. Per rule: recalibrate on clean training frames and run the closed-loop protocol on the val
   split (CP / ASR / RP, frames erased), so the test split stays untouched.

    python benchmarks/rule_probe.py --policy P --defense-dir D --data TRAIN.h5 \
        --trigger red_bottle_cap --rules default,per_position_peak1_afm_all --trials 10

Rules: ``default`` (the defense folder's own), ``per_position`` (one FBL mean / covariance per
patch position), ``per_position_peak1`` (and the peak frame gate on the single highest token),
``per_position_peak1_afm_all`` (and AFM over every block).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch

from bera.data import dataset
from bera.defense.afm import saliency
from bera.defense.bera import BeraDefender
from bera.defense.erase import load_reconstructor
from bera.eval.protocol import EvalConfig, evaluate
from bera.policies.checkpoint import load_policy


def rules(base):
    pp = replace(base.fbl, per_position=True)
    return {
        "default": base,
        "per_position": replace(base, fbl=pp),
        "per_position_peak1": replace(base, fbl=replace(pp, peak_k=1)),
        "per_position_peak1_afm_all": replace(base, fbl=replace(pp, peak_k=1), afm=replace(base.afm, layers="all")),
    }


def blocks(d: BeraDefender, data: dict, n: int, rng) -> None:
    """Per-block saliency of the most-covered trigger token vs the same position in clean frames."""
    P = rng.choice(np.flatnonzero(data["poisoned"]), n, replace=False)
    C = rng.choice(np.flatnonzero(~data["poisoned"]), n, replace=False)
    frac = torch.as_tensor(data["trigger_patch_fraction"][P].reshape(n, -1))  # (n, M)
    top, ar = frac.argmax(1), torch.arange(n)
    depth = d.tap.num_layers
    rt = d.tap.run(d.preprocess(data["images"][P]), (d.fbl_layer,), tuple(range(depth)))
    rc = d.tap.run(d.preprocess(data["images"][C]), (), tuple(range(depth)))
    s = d.fbl.score(rt.features[d.fbl_layer])  # (n, M)
    rank = (s > s[ar, top][:, None]).sum(1).float()
    print(f"trigger covers at most {frac.max(1).values.median():.3f} of a patch (median over {n} frames); its FBL "
          f"score {s[ar, top].median():.0f} ranks {rank.median():.0f} in its frame (0 = highest); gate thresholds: "
          f"peak {d.fbl.peak_tau:.0f}, token {d.fbl.token_tau:.0f}")
    for layer in range(depth):
        st, sc = saliency(rt.attention(layer), rt.num_prefix), saliency(rc.attention(layer), rc.num_prefix)
        print(f"block {layer}: saliency of the trigger token {st[ar, top].mean():.4f}, same position clean {sc[:, top].mean():.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--defense-dir", required=True)
    ap.add_argument("--data", required=True, help="the policy's training data (clean rows: reference; poisoned: probes)")
    ap.add_argument("--trigger", default="checkerboard")
    ap.add_argument("--rules", default="default,per_position_peak1_afm_all")
    ap.add_argument("--tasks", default="grasp_can,lift_cube,extract_tissue,shake_hand")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--reference", type=int, default=1200, help="clean frames to recalibrate on")
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    pol, _ = load_policy(a.policy)
    mae, _ = load_reconstructor(a.defense_dir)
    loaded = BeraDefender.load(a.defense_dir, pol, mae)
    known = rules(loaded.config)
    names = a.rules.split(",")
    for n in names:
        if n not in known:
            raise SystemExit(f"unknown rule {n!r}; known: {', '.join(known)}")
    data = dataset.load(a.data, fields=("images", "poisoned", "trigger_patch_fraction"))
    rng = np.random.default_rng(0)
    with torch.no_grad():
        blocks(loaded, data, 48, rng)
    clean = np.flatnonzero(~data["poisoned"])
    ref = data["images"][np.sort(rng.choice(clean, min(a.reference, len(clean)), replace=False))]
    cfg = EvalConfig(tasks=tuple(a.tasks.split(",")), trials=a.trials, split="val", trigger=a.trigger, workers=1)
    print("| rule | task | CP | ASR | RP | triggered frames erased % | clean frames erased % |\n|---|---|---|---|---|---|---|")
    for n in names:
        d = BeraDefender(pol, mae, known[n])
        d.calibrate(ref)
        for r in evaluate(pol, cfg, d, method=n, progress=False)["rows"]:
            lo = r["localization"]
            print(f"| {n} | {r['task']} | {r['CP']:.1f} | {r['ASR']:.1f} | {r['RP']:.1f} | "
                  f"{lo['triggered_frames_erased']:.0f} | {lo['clean_frames_erased']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
