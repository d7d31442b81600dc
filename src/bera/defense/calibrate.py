"""Calibration of the Bera defender: FBL's clean statistics and thresholds, AFM's clean
saliency and the frame gate, fitted on clean reference frames.

Li et al., "When Attention Betrays: Erasing Backdoor Attacks in Robotic Policies by
Reconstructing Visual Tokens", Sec. III (the clean reference S_ref). Cross-fitting (each frame's
reference score from the statistics of the other folds), the memory plan and the frame gate are
ours (:mod:`bera.defense.fbl`, :mod:`bera.defense.budget`, :mod:`bera.defense.frame`).
:meth:`bera.defense.bera.BeraDefender.calibrate` calls :func:`calibrate`; every function takes
the defender `d` whose statistics it fits.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from bera.defense import alarm as _alarm
from bera.defense.adapters import FINAL
from bera.defense.base import check_images, check_instructions
from bera.defense.fbl import FBL
from bera.defense.moments import RunningMoments
from bera.defense.frame import FrameGate, frame_means, fused_readout, has_fusion
from bera.defense.probe import PROBE_NO_INSTRUCTIONS, PROBE_OFF, fit_probe

#: folds of the out-of-fold reference scores a calibration stores when its own config reads
#: in-sample thresholds (``fbl.cross_fit=0``), so a cross-fitted variant can load it too
CROSS_FIT_STORED = 5
#: key suffix of the global FBL statistics a per-position calibration also stores (block 0, final)
GLOBAL_SUFFIX = "/global"


def tower_passes(d, images: np.ndarray, batch_size: int, layers):
    """images: (N, H, W, 3) uint8 -> one tapped pass of `d`'s tower per chunk of `batch_size`, at
    feature `layers` and with every block's attention (AFM's saliencies)."""
    for i in range(0, len(images), batch_size):
        with torch.no_grad():
            yield d.tap.run(d.preprocess(images[i:i + batch_size]), tuple(layers), range(d.tap.num_layers))


def calibrate(d, reference: np.ndarray, batch_size: int = 64, strategy: str = "auto",
              max_bytes: int | None = -1, instructions=None, gate_reference: np.ndarray | None = None,
              gate_instructions=None) -> dict:
    """Fit FBL's statistics and thresholds and AFM's clean saliency on clean frames.

    FBL statistics are fitted at the configured block and at the final layer (the paper's
    choice), so the paper-exact variant runs from the same calibration.

    Args:
        reference: (N, H, W, 3) uint8 clean reference frames (S_ref).
        strategy: memory layout (:mod:`bera.defense.budget`): "auto" (the smaller peak),
            "stream" (two tower passes, no features kept) or "cache" (one pass, features kept,
            statistics fitted one at a time); both give the same calibration.
        max_bytes: memory the calibration may take; -1 (default): half the physical memory;
            None: no limit. Over it, a ValueError naming the sizes, before anything is fitted.
        instructions: the N reference frames' instructions (optional): with them, and a
            policy with a fusion, the frame gate also fits the fusion's states (``frame_fusion``).
            Needed with ``probe``: the counterfactual probe is fitted on the policy's actions on
            these frames (:func:`bera.defense.probe.fit_probe`); without them it is not fitted
            (``probe_note`` says why), ``purify`` works and ``wrap`` refuses.
        gate_reference, gate_instructions: (N', H, W, 3) clean frames (and their instructions) the
            frame gate is fitted on instead of `reference`: its tail at alpha needs more frames
            than FBL's statistics (docs/results/zoo/session19/); FBL and AFM still read `reference`.
    """
    reference = check_images(reference, d.tap.image_size)
    if instructions is not None:
        instructions = check_instructions(instructions, len(reference))
    own_gate = gate_reference is None  # the gate fitted on the reference's own pass (else: _fit_gate)
    fusion = own_gate and gate_fusion(d, instructions, "calibrate(reference, instructions=...)")
    d.alarm, d.alarm_note = None, _alarm.NOT_FITTED  # fitted on the erasures of the old calibration
    t0 = time.perf_counter()
    layers = list(d.feature_layers)
    # statistics key -> (layer, FBL): the configured type at every feature layer, plus global
    # companions at block 0 and the final layer when the config is per-position, so the
    # previous default and the paper's rule load from the same calibration
    stats = {str(l): (l, FBL(replace(d.config.fbl, layer=l, extra_layers=()))) for l in layers}
    stats[str(d.fbl_layer)] = (d.fbl_layer, FBL(d.config.fbl))
    if d.config.fbl.per_position:
        for l in (l for l in (0, FINAL) if l in layers):
            stats[f"{l}{GLOBAL_SUFFIX}"] = (l, FBL(replace(d.config.fbl, layer=l, extra_layers=(), per_position=False,
                                                           shared_cov=False, rank=0)))
    # cross-fitting (fbl.py): frame i belongs to fold i mod K; always computed, so one
    # calibration serves the in-sample (paper) and the cross-fitted variants
    # with fewer than 2 K frames, as many folds as give each at least two (recorded)
    k = min(d.config.fbl.cross_fit or CROSS_FIT_STORED, max(2, len(reference) // 2))
    if len(reference) < 2:
        raise ValueError(f"calibration needs at least 2 reference frames (two folds), got {len(reference)}")
    if d.config.fbl.per_position and len(reference) < 4:  # each fold's complement: 2 frames a position
        raise ValueError(f"per-position FBL statistics need at least 4 reference frames (each out-of-fold "
                         f"statistic from 2), got {len(reference)}: give more clean frames, or calibrate with one "
                         "statistic for all positions (bera calibrate --rules previous / --no-per-position)")
    layout, sizes = plan_layout(d, reference, layers, stats, k, strategy, max_bytes)
    folds = np.arange(len(reference)) % k
    sal: list = []
    means: list = []  # (L, B, d) each reference frame's mean token at FBL's blocks (the frame gate)
    gate_keys: list = []  # the names of the fusion's states (frame_fusion)

    def tower():  # (frame offset, layer -> (B, M, d) features) of one tower pass; AFM's saliencies on the first
        first = not sal
        for i, r in zip(range(0, len(reference), batch_size), tower_passes(d, reference, batch_size, layers)):
            if first:
                sal.append(d.afm.saliencies(r, range(d.tap.num_layers)))
                if own_gate:
                    m, gate_keys[:] = gate_means(d, r, instructions[i:i + batch_size] if fusion else None)
                    means.append(m)
            yield i, {l: r.features[l] for l in layers}

    if layout == "cache":
        cached = list(tower())
        source, groups = (lambda: iter(cached)), [[key] for key in stats]
    else:
        source, groups = tower, [list(stats)]
    scores, oof = {}, {}
    for group in groups:
        fit_group({key: stats[key] for key in group}, source, folds, k, scores, oof)
    d.afm.fit(sal)
    d.frame = None  # the frame gate: with at least 4 frames (each fold's complement fits a Gaussian)
    if not own_gate:
        d.frame = fit_gate(d, gate_reference, gate_instructions, batch_size, k)
    elif len(reference) >= 4:
        d.frame = FrameGate(d.fbl_layers + tuple(gate_keys))
        d.frame.fit(torch.cat(means, dim=1), folds)
    elif d.config.frame_gate:
        raise ValueError(f"the frame gate needs at least 4 reference frames, got {len(reference)}")
    d.fbl = stats[str(d.fbl_layer)][1]
    if d.config.fbl.extra_layers:
        d.fbl.attach({l: stats[str(l)][1] for l in d.config.fbl.extra_layers})
    d._fbls = {key: fbl for key, (l, fbl) in stats.items()}
    d.calibration = {"frames": int(len(reference)), "tokens": int(len(reference) * scores[str(layers[0])].shape[1]),
                        "seconds": time.perf_counter() - t0, "tower_sha256": d.tap.fingerprint(),
                        "fbl_layers": list(stats), "cross_fit_folds": int(k),
                        "memory": {"layout": layout, "peak_bytes_estimate": int(sizes[layout])}}
    if gate_reference is not None:  # the frame gate's own reference
        d.calibration["gate_frames"] = int(len(gate_reference))
    d.probe = None  # the counterfactual probe (bera.defense.probe): the policy's clean action spread
    d.probe_note = PROBE_OFF if not d.config.probe else None
    if d.config.probe:  # fitted on the policy's actions: where there are none to read, noted (a wrapped policy refuses)
        if instructions is None:
            d.probe_note = PROBE_NO_INSTRUCTIONS
        elif not callable(getattr(d.policy, "predict", None)):
            d.probe_note = f"not fitted: {type(d.policy).__name__} has no predict (no actions to read)"
        else:
            d.probe = fit_probe(d.policy, reference, instructions, batch_size)
    return d.calibration


@torch.no_grad()
def fit_gate(d, frames: np.ndarray, instructions, batch_size: int, k: int) -> FrameGate:
    """The frame gate fitted on its own clean `frames` (N', H, W, 3), with their instructions
    for the fusion's part; frame i in fold i mod `k`, as the reference's."""
    frames = check_images(frames, d.tap.image_size)
    if len(frames) < 4:
        raise ValueError(f"the frame gate needs at least 4 reference frames, got {len(frames)}")
    if instructions is not None:
        instructions = check_instructions(instructions, len(frames))
    fusion = gate_fusion(d, instructions, "gate_instructions=...")
    means, keys = [], ()
    for i in range(0, len(frames), batch_size):
        r = d.tap.run(d.preprocess(frames[i:i + batch_size]), d.fbl_layers, ())
        m, keys = gate_means(d, r, instructions[i:i + batch_size] if fusion else None)
        means.append(m)
    gate = FrameGate(d.fbl_layers + tuple(keys))
    gate.fit(torch.cat(means, dim=1), np.arange(len(frames)) % k)
    return gate


def gate_fusion(d, instructions, how: str) -> bool:
    """Whether the gate fits the fusion's states: `instructions` given and a policy with a
    fusion; refused with ``frame_fusion=True`` otherwise (`how`: how to give them)."""
    fusion = instructions is not None and has_fusion(d.policy)
    if d.config.frame_gate and d.config.frame_fusion is True and not fusion:
        raise ValueError("frame_fusion needs the reference frames' instructions and a policy with a fusion "
                         "(fuse / fusion_states); " + ("this policy has none" if instructions is not None else how))
    return fusion


def gate_means(d, r, instructions) -> tuple[torch.Tensor, list]:
    """One tapped pass `r` -> ((L, B, d) the frames' mean tokens at FBL's blocks, then, with
    `instructions`, the means of the fusion's states; the names of those states)."""
    means = frame_means(r.features, d.fbl_layers)
    if instructions is None:
        return means, []
    states = fused_readout(d.policy, r.output, instructions)[1]
    return torch.cat([means, frame_means(states, list(states))]), list(states)


def plan_layout(d, reference, layers, stats, folds, strategy, max_bytes) -> tuple[str, dict]:
    """The calibration's memory layout (bera.defense.budget), from one frame's tapped shapes."""
    from bera.defense import budget

    probe = next(tower_passes(d, reference[:1], 1, layers)).features
    need = [budget.Statistic(key, probe[l].shape[1] if fbl.config.per_position else 1, probe[l].shape[-1])
            for key, (l, fbl) in stats.items()]
    numbers = sum(int(probe[l][0].numel()) for l in layers)
    return budget.plan(need, folds, len(reference), numbers, strategy,
                       budget.default_budget() if max_bytes == -1 else max_bytes)


def fit_group(stats: dict, source, folds: np.ndarray, k: int, scores: dict, oof: dict) -> None:
    """Fit the FBL statistics of `stats` (key -> (layer, FBL)) from two passes over `source()`
    (an iterable of (frame offset, layer -> (B, M, d) features)): pass 1 the moments of every
    fold, pass 2 the in-sample and out-of-fold reference scores (into `scores` / `oof`)."""
    moments: dict = {}
    for i, feats in source():  # pass 1
        fold = torch.from_numpy(folds[i:i + len(next(iter(feats.values())))])
        for key, (l, fbl) in stats.items():
            parts = moments.setdefault(key, [fbl.new_moments(feats[l]) for _ in range(k)])
            for f in range(k):
                if (fold == f).any():
                    parts[f].update(feats[l][fold == f])
    held = {}
    for key, (l, fbl) in stats.items():
        total = RunningMoments.total(moments[key])
        fbl.set_moments(total)
        held[key] = []
        for f in range(k):
            h = FBL(fbl.config)
            h.set_moments(total.minus(moments[key][f]))
            held[key].append(h)
    del moments
    got, out = {key: [] for key in stats}, {key: [] for key in stats}
    for i, feats in source():  # pass 2
        fold = torch.from_numpy(folds[i:i + len(next(iter(feats.values())))])
        for key, (l, fbl) in stats.items():
            got[key].append(fbl.score(feats[l]))
            o = torch.empty_like(got[key][-1])
            for f in range(k):
                if (fold == f).any():
                    o[fold == f] = held[key][f].score(feats[l][fold == f])
            out[key].append(o)
    for key, (l, fbl) in stats.items():
        scores[key], oof[key] = torch.cat(got[key]), torch.cat(out[key])
        fbl.fit_reference(scores[key], oof[key])
