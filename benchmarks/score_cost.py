"""Where the default's clean-frame cost goes: FBL's per-position scores inside the defended pass.

    python benchmarks/score_cost.py --policy models/default/policy --defense-dir models/default/defense --repeats 200

At batch 1 on rendered clean test frames, each repeat times, interleaved and rotated:

* ``tap+head``: the tapped vision pass and the action head (what a clean frame needs besides FBL);
* ``tap+scores+head``: the same with FBL's scores (and the clean test) in between, as
  :class:`bera.defense.defended.DefendedPolicy` runs a clean frame;
* ``scores``: FBL's scores of the same tapped pass, run again right after it (its statistics hot);
* ``tap+bound+head`` and ``bound``: the same two with the clean test run on FBL's upper bound
  first (:meth:`bera.defense.fbl.FBL.bound_features`; the exact scores deferred to when
  ``last_info`` is read), as DefendedPolicy runs a clean frame now.

It also reports the share of the clean frames the bound alone finds clean (``certified``), and
with ``--certify-frames N`` that share on N clean val-split scenes for each share of the
directions kept in ``--bound-shares`` (the default's is ``bera.defense.bound.BOUND_SHARE``).
With ``--chunk-frames N`` it cuts N clean val scenes into chunks of 32 and, on the chunks where the
bound leaves some frame unsure, times the localization with only those frames scored exactly (as
:meth:`bera.defense.bera.BeraDefender.localize` does) against the whole chunk scored (``chunks``).
Two roads not taken, measured: ``--adaptive-k C,..`` (with ``--certify-frames``) a bound whose kept
directions are chosen per position from the reference spectrum (:func:`adaptive_certified`), and
``--partial`` exact scores on only the (block, position) pairs whose bound could matter
(:func:`partial_exactness`).

It reports the medians, and ``inside - alone`` = median(tap+scores+head - tap+head) - median(scores):
the time the scores cost the pass beyond their own, e.g. by evicting the policy's weights from
the cache. It also reports the precisions' spectrum (:func:`spectrum`): per block, how many of each
position's d directions have a covariance eigenvalue under 1% / 5% of the ridge eps. Those
directions all weigh within 1% / 5% of 1/eps in the score. It also gives how many positions have
no such direction. Timing only; nothing about detection quality.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def spectrum(fbl) -> list[dict]:
    """Per block of a per-position FBL: the share of directions whose covariance eigenvalue is
    under 1% / 5% of eps (median over positions), and the positions with none under 5%."""
    out = []
    for name, part in [(fbl.config.layer, fbl), *fbl.parts.items()]:
        w = torch.linalg.eigvalsh(part.prec.double())  # (M, d), eigenvalues of (cov + eps I)^-1
        lam = 1.0 / w - part.config.eps  # the covariance's
        under = {f: (lam < f * part.config.eps).sum(1) for f in (0.01, 0.05)}
        out.append({"block": name, "positions": int(lam.shape[0]), "dim": int(lam.shape[1]),
                    "median_directions_under_1pct_eps": float(under[0.01].double().median()),
                    "median_directions_under_5pct_eps": float(under[0.05].double().median()),
                    "positions_with_none_under_5pct": int((under[0.05] == 0).sum())})
    return out


def certified_by_share(d, policy, images: np.ndarray, shares) -> dict:
    """share of the directions kept -> the share of `images` (N, H, W, 3), all clean, whose bound
    alone passes the clean test (their exact scores are not looked at)."""
    from bera.defense import bound as bound_module

    keep = bound_module.BOUND_SHARE
    out = {}
    try:
        with torch.no_grad():
            feats = [d.tap.run(policy.preprocess(images[i:i + 64]), d.feature_layers, ()).features
                     for i in range(0, len(images), 64)]
            for share in shares:
                bound_module.BOUND_SHARE = share
                for f in (d.fbl, *d.fbl.parts.values()):
                    f._bound_cache = None
                ok = [~d.fbl.may_hit(d.fbl.bound_features(x)) for x in feats]
                out[str(share)] = float(torch.cat(ok).float().mean())
    finally:
        bound_module.BOUND_SHARE = keep
        for f in (d.fbl, *d.fbl.parts.values()):
            f._bound_cache = None
    return out


def adaptive_certified(d, policy, images: np.ndarray, factors) -> dict:
    """A bound with its kept directions chosen per (block, position) instead of BOUND_SHARE of
    each: for each factor c, the fewest directions whose dropped terms' expected sum under the
    reference covariance, sum_(i >= k) (lambda_max - w_i) lambda_i over the block's normalizer, is
    at most c x frame_tau (the clean test's median level). Per c: the mean and 50/90/100th
    percentile of k, and the share of `images` (N, H, W, 3), all clean, that bound finds clean;
    ``uniform``: the same share with BOUND_SHARE of every position's directions, as shipped."""
    from bera.defense import bound as bound_module

    f = d.fbl
    blocks = [(f.config.layer, f, max(f.scale, 1e-12))] + [(l, p, max(p.token_tau, 1e-12)) for l, p in f.parts.items()]
    eig = []
    for l, p, norm in blocks:
        w, v = torch.linalg.eigh(p.prec.double())  # (M, d) ascending, (M, d, d)
        lam = (1.0 / w - p.config.eps).clamp_min(0)  # the covariance's eigenvalues
        terms = (w[:, -1:] - w) * lam / norm  # (M, d) each dropped direction's expected share of the bound
        tail = torch.cat([terms.flip(1).cumsum(1).flip(1), torch.zeros(len(w), 1, dtype=w.dtype)], 1)  # tail[:, k]
        eig.append((l, p, norm, w, v, tail))
    with torch.no_grad():
        feats = [d.tap.run(policy.preprocess(images[i:i + 64]), d.feature_layers, ()).features
                 for i in range(0, len(images), 64)]

    def share(ks) -> float:
        ok = []
        for x in feats:
            each = []
            for (l, p, norm, w, v, _), k in zip(eig, ks):
                r = x[l].double() - p.mu.double()  # (B, M, d)
                proj = torch.einsum("bmd,mdk->bmk", r, v).square() * (w[:, -1:] - w).clamp_min(0)  # (B, M, d)
                kept = (proj * (torch.arange(w.shape[1]) < k[:, None])).sum(-1)
                each.append((r.square().sum(-1) * w[:, -1] * (1 + bound_module.BOUND_SLACK) - kept) / norm)
            ok.append(~f.may_hit(torch.stack(each).amax(0).float()))
        return float(torch.cat(ok).float().mean())

    m = eig[0][3].shape[1]
    out = {"uniform": {"k": int(m * bound_module.BOUND_SHARE),
                       "certified": share([torch.full((len(e[3]),), int(m * bound_module.BOUND_SHARE)) for e in eig])}}
    for c in factors:
        ks = [(e[5] <= c * f.frame_tau).double().argmax(1) for e in eig]  # the first k whose tail is small enough
        allk = torch.cat(ks).double()
        out[str(c)] = {"k_mean": float(allk.mean()), "k_p50_p90_max": np.percentile(allk.numpy(), [50, 90, 100]).tolist(),
                       "certified": share(ks)}
    return out


def partial_exactness(d, policy, clean: np.ndarray, trig: np.ndarray) -> dict:
    """How far exact scores on only the (block, position) pairs whose bound is over a level t
    would go, t = min(token_tau, peak_tau, token_tau / ratio): a pair under it can flag nothing
    and moves no threshold, provided the frame's lower median of those partial scores is at most t
    and its peak gate is open or no token is over token_tau. Per kind of frame (N, H, W, 3): the
    share of pairs over t (median, max over frames) and the share of frames so settled."""
    f, c = d.fbl, d.fbl.config
    t = min(f.token_tau, f.peak_tau if c.peak_alpha > 0 else math.inf, f.token_tau / c.ratio if c.ratio > 0 else math.inf)
    out = {"level": t}
    with torch.no_grad():
        for kind, images in (("clean", clean), ("triggered", trig)):
            over, settled = [], []
            for i in range(len(images)):
                feats = d.tap.run(policy.preprocess(images[i:i + 1]), d.feature_layers, ()).features
                sel = ~(f.bound_features(feats, per_block=True) <= t)  # (L, 1, M); NaN: scored
                own = [f.score(feats[c.layer]) / max(f.scale, 1e-12)] + [p.score(feats[l]) / max(p.token_tau, 1e-12)
                                                                          for l, p in f.parts.items()]
                part = torch.where(sel, torch.stack(own), torch.zeros_like(sel, dtype=torch.float32)).amax(0)[0]
                top = float(part.max())
                over.append(float(sel.float().mean()))
                settled.append(float(part.median()) <= t and (top > f.peak_tau or top <= f.token_tau))
            out[kind] = {"frames": len(images), "pairs_over_level_median": float(np.median(over)),
                         "pairs_over_level_max": float(np.max(over)), "settled": float(np.mean(settled))}
    return out


def unsure_chunks(d, policy, images: np.ndarray, repeats: int, batch: int = 32) -> dict:
    """`images` (N, H, W, 3), all clean, in chunks of `batch`: how many chunks hold a frame the
    bound leaves unsure, and on those, localize's time (ms, medians; paired, interleaved, a 32 MB
    array written before each call so the statistics start cold as after a policy pass) with the
    unsure frames alone scored exactly and with the whole chunk scored."""
    with torch.no_grad():
        res = [d.tap.run(policy.preprocess(images[i:i + batch]), d.run_layers, d.afm.layers)
               for i in range(0, len(images), batch)]
        unsure = [int((~torch.isfinite(b).all(1) | d.fbl.may_hit(b)).sum())
                  for b in (d.fbl.bound_features(r.features) for r in res)]
        mixed = [r for r, u in zip(res, unsure) if u]
        ways = {"unsure_frames_only": d._clean_on_bound, "whole_chunk": lambda bound, feats: d._all_clean(bound)[0]}
        times = {n: [] for n in ways}
        junk = torch.zeros(8 * 2 ** 20)
        try:
            for rep in range(repeats if mixed else 0):
                for r in mixed:
                    for n in (list(ways) if rep % 2 else list(ways)[::-1]):
                        d._clean_on_bound = ways[n]
                        junk.add_(1.0)
                        t0 = time.perf_counter()
                        d.localize(r, deferred=True)
                        times[n].append(time.perf_counter() - t0)
        finally:
            d.__dict__.pop("_clean_on_bound", None)
    return {"batch": batch, "chunks": len(res), "chunks_with_unsure_frames": len(mixed), "unsure_frames": unsure,
            "median_ms": {n: 1e3 * float(np.median(v)) if v else None for n, v in times.items()}}


def main(argv=None) -> int:
    from speed import frames, machine_info

    from bera.defense.fail_closed import Deferred
    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--defense-dir", required=True)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--certify-frames", type=int, default=0, help="clean val scenes for the bound's certified share")
    ap.add_argument("--bound-shares", default="0.125,0.25,0.375", help="shares of the directions the bound keeps")
    ap.add_argument("--chunk-frames", type=int, default=0, help="clean val scenes for the chunks of 32 (see the top)")
    ap.add_argument("--adaptive-k", default="", help="factors c for a bound with per-position k (see adaptive_certified), "
                    "measured on the --certify-frames scenes")
    ap.add_argument("--partial", action="store_true", help="how far exact scores on the pairs over a level go (partial_exactness), "
                    "on the --frames clean and triggered test frames")
    ap.add_argument("--out", default="runs/bench/score_cost.json")
    a = ap.parse_args(argv)
    if a.repeats < 3:
        raise SystemExit(f"--repeats must be >= 3, got {a.repeats}")
    torch.set_num_threads(a.threads)
    policy, _ = load_policy(a.policy)
    d = build_defense("bera", policy, a.defense_dir)
    if not d.fbl.config.per_position:
        raise SystemExit(f"{a.defense_dir}: its FBL is not per position; nothing to measure")
    clean, trig, instr, _ = frames(a.frames)

    def tap(x):
        return d.tap.run(policy.preprocess(x), d.run_layers, d.afm.layers)

    def head(r, ins):
        ids, mask = policy.words.encode(ins)
        return policy.decode(policy.action_logits(r.output, ids, mask))

    calls = {"tap+head": lambda x, ins: head(tap(x), ins),
             "tap+scores+head": lambda x, ins: (lambda r: (d.localize(r), head(r, ins)))(tap(x)),
             "scores": None,
             "tap+bound+head": lambda x, ins: (lambda r: (d.localize(r, deferred=True), head(r, ins)))(tap(x)),
             "bound": None}
    names = list(calls)
    times = {n: [] for n in names}
    with torch.no_grad():
        for r in range(a.repeats + 2):
            i = r % len(clean)
            x, ins = clean[i:i + 1], instr[i:i + 1]
            for n in names[r % len(names):] + names[:r % len(names)]:
                if n in ("scores", "bound"):
                    res = tap(x)
                    t0 = time.perf_counter()
                    d.localize(res, deferred=n == "bound")
                else:
                    t0 = time.perf_counter()
                    calls[n](x, ins)
                if r >= 2:  # two warm-up rounds
                    times[n].append(time.perf_counter() - t0)
        certified = float(np.mean([isinstance(d.localize(tap(clean[i:i + 1]), deferred=True)["scores"], Deferred)
                                   for i in range(len(clean))]))
    med = {n: 1e3 * float(np.median(v)) for n, v in times.items()}
    diff = 1e3 * float(np.median(np.array(times["tap+scores+head"]) - np.array(times["tap+head"])))
    diff_bound = 1e3 * float(np.median(np.array(times["tap+bound+head"]) - np.array(times["tap+head"])))
    doc = {"command": "python benchmarks/score_cost.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "machine": machine_info(), "threads": a.threads, "batch": 1, "repeats": a.repeats,
           "median_ms": med, "scores_inside_ms": diff, "inside_minus_alone_ms": diff - med["scores"],
           "bound_inside_ms": diff_bound, "clean_frames_certified_by_the_bound": certified,
           "precision_mb_per_frame": sum(p.prec.numel() * p.prec.element_size() for p in [d.fbl, *d.fbl.parts.values()]) / 2 ** 20,
           "spectrum": spectrum(d.fbl)}
    print(f"median ms: tap+head {med['tap+head']:.2f}, tap+scores+head {med['tap+scores+head']:.2f}, "
          f"scores alone {med['scores']:.2f}; scores inside the pass {diff:.2f} (paired median), "
          f"beyond their own {diff - med['scores']:.2f}; precisions {doc['precision_mb_per_frame']:.1f} MB a frame")
    print(f"  with the bound first: tap+bound+head {med['tap+bound+head']:.2f}, bound alone {med['bound']:.2f}, "
          f"inside the pass {diff_bound:.2f}; clean frames the bound finds clean {100 * certified:.0f}%")
    if a.certify_frames:
        doc["certified_by_share"] = certified_by_share(d, policy, frames(a.certify_frames, trigger=False, split="val"),
                                                       [float(x) for x in a.bound_shares.split(",") if x])
        print(f"  clean val frames the bound finds clean ({a.certify_frames}), by the share of directions kept: "
              + ", ".join(f"{k} {100 * v:.1f}%" for k, v in doc["certified_by_share"].items()))
    if a.adaptive_k:
        if not a.certify_frames:
            raise SystemExit("--adaptive-k needs --certify-frames N")
        ad = doc["adaptive_k"] = adaptive_certified(d, policy, frames(a.certify_frames, trigger=False, split="val"),
                                                    [float(x) for x in a.adaptive_k.split(",") if x])
        print(f"  per-position k: uniform k {ad['uniform']['k']} finds {100 * ad['uniform']['certified']:.1f}% clean; "
              + ", ".join(f"c {k}: mean k {v['k_mean']:.1f}, {100 * v['certified']:.1f}%" for k, v in ad.items() if k != "uniform"))
    if a.partial:
        pe = doc["partial"] = partial_exactness(d, policy, clean, trig)
        print(f"  exact scores on the pairs over {pe['level']:.3f} only: " + "; ".join(
            f"{k} frames, pairs over it median {100 * v['pairs_over_level_median']:.0f}% (max {100 * v['pairs_over_level_max']:.0f}%), "
            f"settled {100 * v['settled']:.0f}%" for k, v in pe.items() if k != "level"))
    if a.chunk_frames:
        ch = doc["chunks"] = unsure_chunks(d, policy, frames(a.chunk_frames, trigger=False, split="val"), max(3, a.repeats // 10))
        t = ch["median_ms"]
        print(f"  chunks of {ch['batch']} clean val frames: {ch['chunks_with_unsure_frames']} of {ch['chunks']} hold a frame the "
              f"bound leaves unsure" + (f"; on those, localize {t['unsure_frames_only']:.2f} ms with only those frames scored, "
                                         f"{t['whole_chunk']:.2f} ms with the whole chunk scored" if ch["chunks_with_unsure_frames"] else ""))
    for s in doc["spectrum"]:
        print(f"  block {s['block']}: of {s['dim']} directions, median {s['median_directions_under_1pct_eps']:.0f} under 1% "
              f"of eps, {s['median_directions_under_5pct_eps']:.0f} under 5%; "
              f"{s['positions_with_none_under_5pct']} of {s['positions']} positions with none under 5%")
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(doc, f, indent=1)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
