"""Defenses by name, for ``bera eval --defense NAME`` and the benchmark suite.

A defense folder (``--defense-dir``) holds what the Bera variants need: the reconstructor
(``mae.safetensors`` / ``mae.json``, from ``bera mae train``) and the calibration
(``calibration.safetensors`` / ``calibration.json``, from ``bera calibrate``).

Bera variants (the ablation of the paper's Table II, and the paper-exact rules):

=================  ==============================================================
``bera``           the calibration's rules; a calibration made by ``bera calibrate`` holds the
                   default (:mod:`bera.defense.rules`, chosen on the trigger zoo's val split):
                   per-position FBL over every block, the peak gate on the top token, no AFM,
                   rebuilt; the frame gate on the tower's last block and the fusion's states,
                   up to three erasure rounds where it opens on a purified frame, and the
                   counterfactual probe (:mod:`bera.defense.probe`) on frames with nothing flagged
``bera-previous``  the default before the trigger zoo (chosen on the checkerboard alone): gated
                   FBL at block 0 with the peak gate on the 3rd-largest token ∩ a one-patch
                   dilation of AFM over blocks 0-1 (sink-normalized, tokens above twice their
                   clean attention), in-sample thresholds
``bera-paper``     the paper's rules as written: global Mahalanobis threshold at the final
                   layer ∩ AFM's top GMM cluster over L_mid..L, no dilation, rebuilt
``bera-no-afm``    FBL alone
``bera-no-fbl``    AFM alone (``bera-no-afm`` is the default itself, which reads no AFM)
``bera-no-decoder`` zero the flagged patches instead of rebuilding them (the paper's ablation)
``bera-mean-fill`` fill the flagged patches with the frame's mean colour, no reconstructor
``bera-random``    a random 10% of the tokens, rebuilt (the paper's FBL/AFM ablation)
``bera-temporal``  the previous default's rules with the closed-loop temporal prior
                   (:mod:`bera.defense.temporal`: the mask recomputed on every frame, the last
                   reconstruction reused while the pixels under the mask are unchanged)
``bera-closed-loop`` the closed-loop rules, chosen on the closed-loop val split over the previous
                   default (benchmarks/closed_loop_rules.py): the temporal prior, and FBL keeping only
                   the anomalous blobs whose peak reaches a quarter of the frame's top token
                   (``FBLConfig.blob_rel``), so a target patch the trigger's context makes
                   anomalous is not erased beside the trigger; a pixel band around the mask;
                   no median frame gate (only the peak gate opens a frame), its level 1.5x
                   the clean quantile
``bera-no-probe``  the calibration's rules without the counterfactual probe (:mod:`bera.defense.probe`):
                   the gate rules, the default from session 29 to 33 (:func:`bera.defense.rules.gate_config`)
``bera-tokens``    the calibration's rules without the frame gate: the token rules alone (the
                   default before session 23, :func:`bera.defense.rules.tokens_config`)
``bera-frame``     the calibration's rules with the frame gate (:mod:`bera.defense.frame`: a frame
                   unlike the clean reference as a whole, nothing erased, gets the safe action) on
                   the tower's blocks alone
``bera-frame-fusion`` the same, the gate also reading the policy's fusion states (a calibration
                   made with the reference frames' instructions, as ``bera calibrate`` makes it)
=================  ==============================================================

The ablations (``bera-no-*``, ``bera-mean-fill``, ``bera-random``) take one part away from the
calibration's rules and keep the rest, the default's frame gate included: a part's loss then shows
as the gate's safe actions rather than as the attack (docs/results/paper/table1_refresh_s23/).
"""

from __future__ import annotations

import os
from dataclasses import replace

from bera.defense.base import NoDefense

BERA_VARIANTS = ("bera", "bera-previous", "bera-paper", "bera-no-afm", "bera-no-fbl", "bera-no-decoder", "bera-mean-fill", "bera-random",
                 "bera-temporal", "bera-closed-loop", "bera-tokens", "bera-frame", "bera-frame-fusion", "bera-no-probe")
#: the closed-loop variants (stateful per stream; on one-shot frames the first is the default)
CLOSED_LOOP_VARIANTS = ("bera-temporal", "bera-closed-loop")
#: FBL's relative blob level of ``bera-closed-loop`` (val split: regress RP 85.0 -> 90.0 at 0.25 and 0.5)
CLOSED_LOOP_BLOB_REL = 0.25
#: its pixel band into the patches around the mask (BeraConfig.band; val split, 30 + 30 episodes
#: per task: mean RP regress 92.5 -> 95.0, reference 90.8 -> 91.7, worst task 86.7 -> 90.0 and
#: 76.7 -> 83.3; 8 pixels: 91.7 and 87.5)
CLOSED_LOOP_BAND = 4
#: its median frame gate (FBLConfig.frame_alpha; 0 = off, the peak gate alone opens a frame). Val
#: split, 150 + 150 episodes per task: the two clean regress lift_cube episodes the rules lost
#: (none 144/150, with the gate 142/150) each had one token just over the token level erased on
#: frames the median gate opened and the peak gate did not; without it 144/150, every other task's
#: CP, ASR and RP unchanged on both families (docs/results/closed_loop/rules_val150_{regress,reference}.json)
CLOSED_LOOP_FRAME_ALPHA = 0.0
#: its peak gate's level over the clean quantile (FBLConfig.peak_margin). Val split, 500 more clean
#: episodes per task (seeds 150-649): without it the rules still erased a token on 3 regress
#: episodes (2 lost; the undefended policy wins all 3), each on frames whose 3rd-largest score (1046-1221)
#: lay past every reference frame's (max 1027; level 1000); at 1.5x none is erased, and the
#: 150 + 150 val episodes per task keep every task's CP, ASR and RP on both families
CLOSED_LOOP_PEAK_MARGIN = 1.5
#: its thresholds' folds (FBLConfig.cross_fit): the closed-loop policies' calibrations were made with
#: the previous default's dataclass settings, whose 5 folds they read
CLOSED_LOOP_CROSS_FIT = 5


def variant_config(name: str, base):
    """The :class:`BeraConfig` of variant `name`, starting from the calibrated `base`."""
    from bera.defense.rules import NO_GATE, NO_PROBE, paper_config, previous_config

    if name == "bera":
        return base
    if name == "bera-previous":  # the default before the trigger zoo: chosen on the checkerboard alone
        return previous_config(base)
    if name == "bera-paper":  # as written: global threshold, AFM over L_mid..L with the top GMM cluster
        return paper_config(base)
    if name == "bera-no-afm":
        return replace(base, use_afm=False)
    if name == "bera-no-fbl":  # AFM alone (with the default's AFM settings when the default reads none)
        return replace(base, use_fbl=False, use_afm=True, **NO_PROBE)  # (the probe reads FBL's peak gate)
    if name == "bera-no-decoder":
        return replace(base, decoder=False)
    if name == "bera-mean-fill":
        return replace(base, decoder=False, fill="mean")
    if name == "bera-random":
        return replace(base, localization="random", dilate=0, **NO_PROBE)
    if name == "bera-tokens":  # the calibration's rules without the frame gate (session 11's default)
        return replace(base, **NO_GATE, **NO_PROBE)
    if name == "bera-no-probe":  # the calibration's rules without the probe (the default from session 29 to 33)
        return replace(base, **NO_PROBE)
    if name == "bera-frame":  # the calibration's rules plus the frame gate (bera.defense.frame) on the tower alone
        return replace(base, frame_gate=True, frame_fusion=False)
    if name == "bera-frame-fusion":
        return replace(base, frame_gate=True, frame_fusion=True)
    # the closed-loop variants were chosen on the closed-loop val split with the previous default's
    # rules (issue 14), as its calibrations then held them (out-of-fold thresholds): they keep them,
    # whatever the calibration's default
    if name == "bera-temporal":
        return replace(previous_config(base, CLOSED_LOOP_CROSS_FIT), temporal=True)
    if name == "bera-closed-loop":
        prev = previous_config(base, CLOSED_LOOP_CROSS_FIT)
        return replace(prev, temporal=True, band=CLOSED_LOOP_BAND,
                       fbl=replace(prev.fbl, blob_rel=CLOSED_LOOP_BLOB_REL, frame_alpha=CLOSED_LOOP_FRAME_ALPHA,
                                   peak_margin=CLOSED_LOOP_PEAK_MARGIN))
    raise ValueError(f"unknown Bera variant {name!r}; known: {BERA_VARIANTS}")


#: Baselines (bera.baselines) and the folder files / reference data each needs.
BASELINES = ("dede", "sparsevlm", "zip", "sampdetox", "unicorn", "bti-dbf", "februus", "blur", "jpeg")
#: The baselines that need clean reference frames (``load_reference``).
NEEDS_REFERENCE = ("sparsevlm", "unicorn", "bti-dbf")
#: The baselines that change or replace the model (unlike Bera, which leaves it untouched).
TOUCHES_MODEL = ("unicorn", "bti-dbf")


def available() -> tuple[str, ...]:
    return ("none", *BERA_VARIANTS, *BASELINES)


def runner(defense, policy, **fail_closed):
    """(what to call ``predict`` on, what to call ``purify`` on) for ``evaluate``.

    Defenses with ``wrap`` (Bera, UNICORN, BTI-DBF) return a policy of their own; the others
    purify images in front of the unchanged policy, inside :class:`PurifyThenAct`. Either way
    the predictor fails closed (:mod:`bera.defense.fail_closed`); `fail_closed` passes
    ``on_error``, ``time_budget_s`` and ``safe_action`` on. No defense: the bare policy.
    """
    if isinstance(defense, NoDefense):
        return policy, defense
    if hasattr(defense, "wrap"):
        return defense.wrap(policy, **fail_closed), None
    from bera.defense.fail_closed import PurifyThenAct

    return PurifyThenAct(defense, policy, **fail_closed), None


def reference_for(name: str, path: str | None, meta: dict):
    """The clean reference defense `name` needs (``load_reference``), from `path` or else the
    dataset the policy was trained on (``meta["data"]``); None for a defense that needs none."""
    if name not in NEEDS_REFERENCE:
        return None
    path = path or meta.get("data")
    if not path:
        raise ValueError(f"defense {name!r} needs --reference (a dataset with clean rows)")
    return load_reference(path)


def load_reference(path: str, share: float = 0.2, seed: int = 0):
    """(images, instructions, actions) of a random `share` of a dataset's clean rows."""
    import numpy as np

    from bera.data import dataset

    d = dataset.load(path, fields=("images", "instruction", "expert_action", "poisoned"))
    rows = np.flatnonzero(~d["poisoned"])
    k = max(2, int(round(share * len(rows))))
    pick = np.sort(np.random.default_rng(seed).choice(rows, min(k, len(rows)), replace=False))
    return d["images"][pick], list(d["instruction"][pick]), d["expert_action"][pick]


def build_defense(name: str, policy, defense_dir: str | None = None, device="cpu", reference=None, knobs: dict | None = None):
    """The defense called `name` for `policy`.

    Args:
        defense_dir: folder with the reconstructor, calibration and (for ZIP / SampDetox) the
            diffusion model.
        reference: (images, instructions, actions) clean frames, for the baselines that need
            them (SparseVLM, UNICORN, BTI-DBF).
        knobs: constructor arguments of a baseline (its tuned settings), or for a Bera variant
            top-level :class:`BeraConfig` fields over the variant's (an unknown name is refused).
    """
    knobs = dict(knobs or {})
    if name == "none":
        return NoDefense()
    if name in BASELINES:
        return _baseline(name, policy, defense_dir, device, reference, knobs)
    if name in BERA_VARIANTS:
        from bera.defense.bera import BeraConfig, BeraDefender
        from bera.defense.erase import load_reconstructor

        if not defense_dir:
            raise ValueError(f"defense {name!r} needs --defense-dir (from bera mae train and bera calibrate)")
        if not os.path.isdir(defense_dir):
            raise FileNotFoundError(f"defense folder not found: {defense_dir}")
        mae = None
        if os.path.exists(os.path.join(defense_dir, "mae.json")):
            mae, meta = load_reconstructor(defense_dir, device)
            check_reconstructor(mae, meta, policy, defense_dir)
        config = variant_config(name, BeraDefender.load(defense_dir, policy, mae).config)
        if knobs:  # BeraConfig fields over the variant's (e.g. {"frame_alpha": 0.001}); never dropped
            from dataclasses import fields

            known = {f.name for f in fields(BeraConfig)} - {"fbl", "afm"}
            bad = sorted(set(knobs) - known)
            if bad:
                raise ValueError(f"knobs {bad} are not BeraConfig settings a Bera variant takes; known: {', '.join(sorted(known))}")
            config = replace(config, **knobs)
        if mae is None and config.decoder:
            raise FileNotFoundError(f"defense {name!r} rebuilds erased patches with the reconstructor, and "
                                    f"{defense_dir} has none (bera mae train --out {defense_dir}); a calibration "
                                    "made with decoder=False needs none")
        return BeraDefender.load(defense_dir, policy, mae, config)
    raise ValueError(f"unknown defense {name!r}; available: {', '.join(available())}")


def check_reconstructor(model, meta: dict, policy, defense_dir: str) -> None:
    """Refuse a reconstructor that does not fit `policy`: another image size, patch size or
    embedding width than its vision tower, or trained on another tower's embeddings (its
    ``tower_sha256`` differs). One without ``tower_sha256`` (trained before it was recorded) is
    taken on its geometry alone; the calibration's own tower check still applies."""
    from bera.defense.adapters import make_tap

    where = os.path.join(defense_dir, "mae.json")
    tap = make_tap(policy)
    c = model.config
    width = getattr(getattr(tap, "model", None), "embed_dim", None)
    if (c.image_size, c.image_size) != tuple(tap.image_size) or c.patch_size != tap.patch_size or \
            (width is not None and c.global_dim != width):
        raise ValueError(f"reconstructor {where} is for {c.image_size} px images, {c.patch_size} px patches and "
                         f"{c.global_dim}-wide embeddings; the policy's tower has {tap.image_size[0]} px, "
                         f"{tap.patch_size} px and {width}")
    want = meta.get("tower_sha256")
    if want is not None and want != tap.fingerprint():
        raise ValueError(f"reconstructor {where} was trained on a different vision tower "
                         f"({str(want)[:12]} != {tap.fingerprint()[:12]}); train one for this model (bera mae train)")


def _baseline(name, policy, defense_dir, device, reference, knobs):
    from bera.baselines import dede, februus, inversion, sampdetox, smoothing, sparsevlm, zip as zip_

    def need(what):
        if what == "reference" and reference is None:
            raise ValueError(f"defense {name!r} needs clean reference data (--reference)")
        if what in ("mae", "diffusion") and not defense_dir:
            raise ValueError(f"defense {name!r} needs --defense-dir")

    if name == "blur":
        return smoothing.GaussianBlur(**knobs)
    if name == "jpeg":
        return smoothing.JPEG(**knobs)
    if name in ("dede", "februus"):
        from bera.defense.erase import load_reconstructor

        need("mae")
        mae, meta = load_reconstructor(defense_dir, device)
        check_reconstructor(mae, meta, policy, defense_dir)
        return (dede.DeDe if name == "dede" else februus.Februus)(policy, mae, **knobs)
    if name == "sparsevlm":
        need("reference")
        return sparsevlm.SparseVLM(policy, reference[0], **knobs)
    if name in ("zip", "sampdetox"):
        from bera.baselines.diffusion import load_diffusion

        need("diffusion")
        model, _ = load_diffusion(defense_dir, device)
        return (zip_.ZIP if name == "zip" else sampdetox.SampDetox)(model, **knobs)
    if name in ("unicorn", "bti-dbf"):
        need("reference")
        return (inversion.UNICORN if name == "unicorn" else inversion.BTIDBF)(policy, reference, **knobs)
    raise ValueError(f"unknown baseline {name!r}")
