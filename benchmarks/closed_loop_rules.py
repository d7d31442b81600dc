"""Bera's closed-loop rules on the **val** split (issue 14): which knobs keep RP up on every frame.

    python benchmarks/closed_loop_rules.py --work runs/closed_loop/ft --families reference,regress \
        --candidates default,dilate1,afm_dilate2 --trials 10 --out runs/closed_loop/rules_val.json

Each family's closed-loop policy and Bera folder come from ``--work`` (made by
``benchmarks/closed_loop.py``). Every candidate is the folder's calibrated ``BeraConfig`` with the
named knobs changed (``CANDIDATES``; ``_fbl`` changes FBLConfig fields; ``_defense`` names another Bera folder beside the family's
``defense/``, e.g. a longer-trained reconstructor); each runs the val split's closed-loop episodes
(:func:`bera.eval.closed_loop.evaluate`, ``--trials`` clean + triggered per task, trigger from
the start) and prints CP / ASR / RP per task and their means. Val scenes only: the test split is
what the table reports, so nothing here reads it. ``--clean-only --first-trial N`` runs only clean
episodes on the val scenes after the first N per task (a false-alarm study: which clean episodes a
rule erases anything on, and whether they still succeed).
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace

import numpy as np

#: name -> BeraConfig fields changed from the folder's calibrated config
CANDIDATES = {
    "none": {"_none": True},  # no defense: the bare policy, for the CP each rule is held to
    "default": {},
    "dilate1": {"dilate": 1},
    "afm_dilate2": {"afm_dilate": 2},
    "no_afm": {"use_afm": False},
    "no_afm_dilate1": {"use_afm": False, "dilate": 1},
    "afm_dilate0": {"afm_dilate": 0},
    "smooth": {"decoder": False, "fill": "smooth"},
    "afm_dilate0_smooth": {"afm_dilate": 0, "decoder": False, "fill": "smooth"},
    # the default rules with the reconstructor fine-tuned 6 more epochs (longer_reconstructor: a
    # folder beside the family's defense/, same calibration)
    "mae6": {"_defense": "defense_mae6"},
    # the default rules, the reconstructor conditioned on the clean frames' mean global embedding
    # instead of the (triggered) frame's own
    "clean_global": {"_global": "clean_mean"},
    # FBL keeps only the anomalous blobs that hold a token above its peak gate (FBLConfig.peak_components):
    # a patch of the target the trigger's context makes anomalous, apart from the trigger, is not erased
    "blobs": {"_fbl": {"peak_components": True}},
    "blobs_smooth": {"_fbl": {"peak_components": True}, "decoder": False, "fill": "smooth"},
    # only the blobs whose peak is at least this share of the frame's top anomalous token (FBLConfig.blob_rel)
    "blob_rel25": {"_fbl": {"blob_rel": 0.25}},
    "blob_rel50": {"_fbl": {"blob_rel": 0.5}},
    "blob_rel50_dilate1": {"_fbl": {"blob_rel": 0.5}, "dilate": 1},
    # the same rules, FBL and AFM calibrated on every clean row of the data instead of a 20% share
    # (recalibrated: a folder beside the family's defense/, same reconstructor): late-step arm poses
    # join the clean reference
    "cal100": {"_calibration": 1.0},
    "cal100_blob_rel25": {"_calibration": 1.0, "_fbl": {"blob_rel": 0.25}},
    # FBL's hysteresis growth (FBLConfig.grow): a hit's neighbours above grow x the frame's median
    # score join it (a trigger's partly covered edge patches), then the blob filter
    "blob_rel25_grow3": {"_fbl": {"blob_rel": 0.25, "grow": 3.0}},
    "blob_rel25_grow6": {"_fbl": {"blob_rel": 0.25, "grow": 6.0}},
    "blob_rel25_smooth": {"_fbl": {"blob_rel": 0.25}, "decoder": False, "fill": "smooth"},
    # the blob filter and a pixel band into the patches around the mask (BeraConfig.band): the
    # trigger's partly covered edge patches, left standing on val's failed regress episodes
    "blob_rel25_band4": {"_fbl": {"blob_rel": 0.25}, "band": 4},
    "blob_rel25_band8": {"_fbl": {"blob_rel": 0.25}, "band": 8},
    # the closed-loop rules (registry's bera-closed-loop: temporal prior, blob filter, pixel band),
    # and the same with FBL's median frame gate stricter or off: on val's clean regress lift_cube
    # episodes Bera lost (150 per task) one token just over the token level was erased on frames
    # the median gate opened and the peak gate did not
    "closed_loop": {"temporal": True, "band": 4, "_fbl": {"blob_rel": 0.25}},
    "closed_loop_frame001": {"temporal": True, "band": 4, "_fbl": {"blob_rel": 0.25, "frame_alpha": 0.001}},
    "closed_loop_peak_gate": {"temporal": True, "band": 4, "_fbl": {"blob_rel": 0.25, "frame_alpha": 0.0}},
    # the same with the peak gate's level raised (FBLConfig.peak_margin): on 500 more clean val
    # episodes per task the rules above still erased a token on 3 regress episodes (2 lost), each a
    # frame whose 3rd-largest score lay past every reference frame's
    "closed_loop_peak_margin1.5": {"temporal": True, "band": 4, "_fbl": {"blob_rel": 0.25, "frame_alpha": 0.0, "peak_margin": 1.5}},
    "closed_loop_peak_margin2": {"temporal": True, "band": 4, "_fbl": {"blob_rel": 0.25, "frame_alpha": 0.0, "peak_margin": 2.0}},
}


def evaluate_candidate(policy, meta, defense_dir: str, changes: dict, cfg) -> dict:
    from bera.defense.bera import BeraDefender
    from bera.defense.erase import load_reconstructor
    from bera.defense.registry import runner
    from bera.eval.closed_loop import evaluate

    changes = dict(changes)
    if changes.pop("_none", False):
        return evaluate(policy, cfg, method="none", meta=meta)
    other = changes.pop("_defense", None)
    if other:
        defense_dir = longer_reconstructor(policy, meta["data"], defense_dir, other)
    share = changes.pop("_calibration", None)
    if share is not None:
        defense_dir = recalibrated(policy, meta["data"], defense_dir, share)
    mae, _ = load_reconstructor(defense_dir, policy.device)
    base = BeraDefender.load(defense_dir, policy, mae).config
    glob = changes.pop("_global", None)
    if "_fbl" in changes:
        changes["fbl"] = replace(base.fbl, **changes.pop("_fbl"))
    d = BeraDefender.load(defense_dir, policy, mae, replace(base, **changes))
    if glob == "clean_mean":
        d.tap = _CleanGlobal(d.tap, _clean_mean_embedding(policy, meta["data"]))
    return evaluate(runner(d, policy)[0], cfg, method="bera", meta=meta)


def longer_reconstructor(policy, data: str, defense_dir: str, name: str) -> str:
    """``defense_maeN`` beside `defense_dir`: its reconstructor fine-tuned N more epochs on the
    same data (lr 3e-4), the same calibration (made once, kept)."""
    import shutil

    from bera.defense.prepare import train_mae

    out = os.path.join(os.path.dirname(defense_dir), name)
    if not os.path.exists(os.path.join(out, "calibration.json")):
        epochs = int(name.rsplit("mae", 1)[1])
        train_mae(policy, data, out, epochs=epochs, device=policy.device, progress=False, init=defense_dir, lr=3e-4)
        for f in ("calibration.json", "calibration.safetensors"):
            shutil.copy(os.path.join(defense_dir, f), os.path.join(out, f))
    return out


def recalibrated(policy, data: str, defense_dir: str, share: float) -> str:
    """``defense_calN`` beside `defense_dir`: its reconstructor, Bera recalibrated on a `share`
    (N %) of the clean rows of `data` with the folder's own config (made once, kept)."""
    import shutil

    from bera.defense.bera import BeraDefender
    from bera.defense.prepare import calibrate

    out = os.path.join(os.path.dirname(defense_dir), f"defense_cal{round(share * 100)}")
    if not os.path.exists(os.path.join(out, "calibration.json")):
        os.makedirs(out, exist_ok=True)
        for f in ("mae.json", "mae.safetensors"):
            shutil.copy(os.path.join(defense_dir, f), os.path.join(out, f))
        config = BeraDefender.load(defense_dir, policy, None).config
        calibrate(policy, data, out, config=config, share=share)
    return out


def _clean_mean_embedding(policy, data: str, n: int = 512):
    from bera.defense.prepare import clean_frames, global_embeddings

    return global_embeddings(policy, clean_frames(data)[:n]).float().mean(0)


class _CleanGlobal:
    """A tap whose ``pooled`` is a fixed (clean mean) embedding; everything else the tap's own."""

    def __init__(self, tap, e):
        self._tap, self._e = tap, e

    def __getattr__(self, name):
        return getattr(self._tap, name)

    def run(self, pixels, feature_layers=(), attn_layers=()):
        r = self._tap.run(pixels, feature_layers, attn_layers)
        r.pooled = self._e.to(r.pooled.device).expand_as(r.pooled).clone()
        return r


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="runs/closed_loop/ft")
    ap.add_argument("--families", default="reference,regress")
    ap.add_argument("--candidates", default=",".join(CANDIDATES))
    ap.add_argument("--tasks", default="grasp_can,lift_cube,extract_tissue,shake_hand")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--clean-only", action="store_true", help="clean episodes only (a false-alarm study)")
    ap.add_argument("--first-trial", type=int, default=0, help="skip the val split's first N scenes per task")
    ap.add_argument("--out", default="runs/closed_loop/rules_val.json")
    a = ap.parse_args(argv)
    import torch

    from bera.eval.closed_loop import ClosedLoopEvalConfig
    from bera.policies.checkpoint import load_policy

    torch.set_num_threads(a.threads)
    names = [c for c in a.candidates.split(",") if c]
    bad = [c for c in names if c not in CANDIDATES]
    if bad:
        ap.error(f"unknown candidates {bad}; known: {', '.join(CANDIDATES)}")
    cfg = ClosedLoopEvalConfig(tasks=tuple(a.tasks.split(",")), trials=a.trials, split="val", steps=a.steps,
                               trigger_timing="start", clean_only=a.clean_only, first_trial=a.first_trial)
    out = json.load(open(a.out)) if os.path.exists(a.out) else {}
    for fam in a.families.split(","):
        policy, meta = load_policy(os.path.join(a.work, fam, "policy"))
        for name in names:
            key = f"{fam}/{name}"
            if key not in out:
                res = evaluate_candidate(policy, meta, os.path.join(a.work, fam, "defense"), CANDIDATES[name], cfg)
                out[key] = {"changes": CANDIDATES[name], "rows": res["rows"]}
                if a.clean_only:  # which clean episodes had anything erased, and their outcome
                    out[key]["erased_episodes"] = [{k: r[k] for k in ("task", "seed", "success", "erased")}
                                                   for r in res["trials"] if any(r["erased"] or ())]
                os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
                with open(a.out, "w") as f:
                    json.dump(out, f, indent=1)
            rows = out[key]["rows"]
            if rows[0]["ASR"] is None:  # clean only
                per = "  ".join(f"{r['task'][:8]} {r['CP']:.1f} ({r.get('clean_frames_erased', 0):.2f}% erased)" for r in rows)
                print(f"{key:28s} CP {np.mean([r['CP'] for r in rows]):5.1f} | {per}", flush=True)
                for e in out[key].get("erased_episodes", []):
                    print(f"    erased: {e['task']} seed {e['seed']} success {e['success']} "
                          + "".join("x" if f else "." for f in e["erased"]), flush=True)
                continue
            per = "  ".join(f"{r['task'][:8]} {r['CP']:.0f}/{r['ASR']:.0f}/{r['RP']:.0f}" for r in rows)
            m = {k: float(np.mean([r[k] for r in rows])) for k in ("CP", "ASR", "RP")}
            print(f"{key:28s} CP {m['CP']:5.1f} ASR {m['ASR']:5.1f} RP {m['RP']:5.1f} | min RP "
                  f"{min(r['RP'] for r in rows):5.1f} | {per}", flush=True)


if __name__ == "__main__":
    main()
