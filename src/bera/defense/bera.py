"""The Bera defender: FBL + AFM + MAE erasure around an unchanged policy.

Li et al., "When Attention Betrays: Erasing Backdoor Attacks in Robotic Policies by
Reconstructing Visual Tokens". One tapped pass of the vision tower gives patch tokens and
attention; FBL flags tokens that leave the clean reference, AFM keeps those deep-layer attention
also singles out (I_backdoor = I_anom ∩ I_filter), the flagged patches (dilated) are masked and
rebuilt by the reconstructor, and the policy runs on the purified image.

    defender = BeraDefender(policy, reconstructor)
    defender.calibrate(clean_reference_images)
    purified, info = defender.purify(images, instructions)     # the shared Defense interface
    safe_policy = defender.wrap(policy)                         # same interface as the policy

``wrap`` reuses the policy's own vision pass: a frame with nothing to erase costs one forward
plus the scoring; only frames with an erasure get a second pass on the purified image. The
wrapped policy fails closed (:mod:`bera.defense.defended`): a frame whose defense raised, gave a
non-finite intermediate or ran past ``time_budget_s`` gets the safe action, never the action of
the unpurified frame. ``purify`` raises :class:`DefenseError` in those cases instead (an image
purifier has no safe image to return); it never returns an unpurified image as purified.

The default rules (:mod:`bera.defense.rules`, chosen over the trigger zoo on val) read no AFM:
FBL alone, per-position statistics over every block. The paper's intersection is the
``bera-paper`` / ``bera-previous`` variant and ``use_afm=True``.

Ablation switches (the paper's Table II): ``use_fbl=False`` (AFM alone), ``use_afm=False``
(FBL alone), ``decoder=False`` (fill the masked pixels instead of rebuilding them: black, as in
the paper's ablation, or ``fill="mean"``, the frame's mean colour), ``localization="random"``
(a random 10% of the tokens).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import replace

import numpy as np
import torch
import bera as _bera
from bera.artifacts import read_artifact, write_artifact
from bera.defense import alarm as _alarm
from bera.defense.adapters import FINAL, make_tap
from bera.defense.afm import AFM
from bera.defense.base import check_images, check_instructions
from bera.defense.config import BeraConfig, method_name
from bera.defense.defended import Clock, DefendedPolicy, Deferred, DefenseError
from bera.defense.erase import Reconstructor, paste, to_pixels
from bera.defense.fbl import FBL, SMALL, RunningMoments, lower_median
from bera.defense.frame import FrameGate, frame_means, fused_readout, has_fusion
from bera.defense.masks import dilate_mask, dilate_pixels, fill_pixels, patch_to_pixel
from bera.defense.temporal import FillPrior

__all__ = ["BeraConfig", "BeraDefender", "Clock", "DefendedPolicy", "DefenseError", "dilate_mask", "fill_pixels",
           "patch_to_pixel"]

#: folds of the out-of-fold reference scores a calibration stores when its own config reads
#: in-sample thresholds (``fbl.cross_fit=0``), so a cross-fitted variant can load it too
CROSS_FIT_STORED = 5
#: key suffix of the global FBL statistics a per-position calibration also stores (block 0, final)
GLOBAL_SUFFIX = "/global"


class BeraDefender:
    """Test-time backdoor erasure for a ViT policy.

    Args:
        policy: the policy (with a ``vision`` tower and ``preprocess``) or any vision tower an
            adapter exists for (then pass `preprocess`).
        reconstructor: a trained :class:`Reconstructor` (needed unless ``decoder=False``).
        config: :class:`BeraConfig`.
        preprocess: images (N, H, W, 3) uint8 -> the tower's input; default ``policy.preprocess``.
    """

    name = "bera"
    touches_model = False

    def __init__(self, policy, reconstructor: Reconstructor | None = None, config: BeraConfig | None = None, preprocess=None):
        if config is None:  # the default rules (bera.defense.rules)
            from bera.defense.rules import default_config

            config = default_config()
        self.config = config
        self.policy = policy
        self.tap = make_tap(policy)
        if self.config.fbl.extra_layers == "all":  # every other block of this tower
            extra = tuple(b for b in range(self.tap.num_layers) if b != self.config.fbl.layer)
            self.config = replace(self.config, fbl=replace(self.config.fbl, extra_layers=extra))
        self.preprocess = preprocess or getattr(policy, "preprocess", None)
        if self.preprocess is None:
            raise ValueError("pass preprocess=... for a tower without a preprocess method")
        self.reconstructor = reconstructor
        self.fbl = FBL(self.config.fbl)
        self.afm = AFM(self.config.afm, self.tap.num_layers)
        self.fbl_layer = self.config.fbl.layer
        #: blocks FBL reads (its own, then its extra ones), and every feature layer a pass taps
        if self.config.band >= self.tap.patch_size:
            raise ValueError(f"band {self.config.band} must be below the tower's patch size {self.tap.patch_size} (pixels)")
        bad = [l for l in self.config.fbl.extra_layers if l != FINAL and not 0 <= l < self.tap.num_layers]
        if bad:
            raise ValueError(f"FBL extra_layers {bad} are not blocks 0..{self.tap.num_layers - 1} of this tower (or 'final')")
        self.fbl_layers = tuple(dict.fromkeys([self.fbl_layer, *self.config.fbl.extra_layers]))
        self.feature_layers = tuple(dict.fromkeys([*self.fbl_layers, FINAL]))  # calibration: the final layer too
        self.run_layers = self.fbl_layers  # a defended pass: only what FBL reads
        self.frame_layers = _frame_layers(self.fbl_layers, self.config.frame_blocks)  # what the frame gate reads
        self.calibration: dict = {}
        #: the counterfactual alarm (bera.defense.alarm): None until fitted or loaded, and why
        self.alarm, self.alarm_note = None, _alarm.NOT_FITTED
        #: the frame gate (bera.defense.frame): fitted by every calibration, read with ``frame_gate``
        self.frame: FrameGate | None = None
        self.name = method_name(self.config)

    # ------------------------------------------------------------ calibration
    def _batches(self, images: np.ndarray, batch_size: int, layers):
        for i in range(0, len(images), batch_size):
            with torch.no_grad():
                yield self.tap.run(self.preprocess(images[i:i + batch_size]), tuple(layers), range(self.tap.num_layers))

    def calibrate(self, reference: np.ndarray, batch_size: int = 64, strategy: str = "auto",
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
            gate_reference, gate_instructions: (N', H, W, 3) clean frames (and their instructions) the
                frame gate is fitted on instead of `reference`: its tail at alpha needs more frames
                than FBL's statistics (docs/results/zoo/session19/); FBL and AFM still read `reference`.
        """
        reference = check_images(reference, self.tap.image_size)
        if instructions is not None:
            instructions = check_instructions(instructions, len(reference))
        own_gate = gate_reference is None  # the gate fitted on the reference's own pass (else: _fit_gate)
        fusion = own_gate and self._gate_fusion(instructions, "calibrate(reference, instructions=...)")
        self.alarm, self.alarm_note = None, _alarm.NOT_FITTED  # fitted on the erasures of the old calibration
        t0 = time.perf_counter()
        layers = list(self.feature_layers)
        # statistics key -> (layer, FBL): the configured type at every feature layer, plus global
        # companions at block 0 and the final layer when the config is per-position, so the
        # previous default and the paper's rule load from the same calibration
        stats = {str(l): (l, FBL(replace(self.config.fbl, layer=l, extra_layers=()))) for l in layers}
        stats[str(self.fbl_layer)] = (self.fbl_layer, FBL(self.config.fbl))
        if self.config.fbl.per_position:
            for l in (l for l in (0, FINAL) if l in layers):
                stats[f"{l}{GLOBAL_SUFFIX}"] = (l, FBL(replace(self.config.fbl, layer=l, extra_layers=(), per_position=False,
                                                               shared_cov=False, rank=0)))
        # cross-fitting (fbl.py): frame i belongs to fold i mod K; always computed, so one
        # calibration serves the in-sample (paper) and the cross-fitted variants
        # with fewer than 2 K frames, as many folds as give each at least two (recorded)
        k = min(self.config.fbl.cross_fit or CROSS_FIT_STORED, max(2, len(reference) // 2))
        if len(reference) < 2:
            raise ValueError(f"calibration needs at least 2 reference frames (two folds), got {len(reference)}")
        if self.config.fbl.per_position and len(reference) < 4:  # each fold's complement: 2 frames a position
            raise ValueError(f"per-position FBL statistics need at least 4 reference frames (each out-of-fold "
                             f"statistic from 2), got {len(reference)}: give more clean frames, or calibrate with one "
                             "statistic for all positions (bera calibrate --rules previous / --no-per-position)")
        layout, sizes = self._plan(reference, layers, stats, k, strategy, max_bytes)
        folds = np.arange(len(reference)) % k
        sal: list = []
        means: list = []  # (L, B, d) each reference frame's mean token at FBL's blocks (the frame gate)
        gate_keys: list = []  # the names of the fusion's states (frame_fusion)

        def tower():  # (frame offset, layer -> (B, M, d) features) of one tower pass; AFM's saliencies on the first
            first = not sal
            for i, r in zip(range(0, len(reference), batch_size), self._batches(reference, batch_size, layers)):
                if first:
                    sal.append(self.afm.saliencies(r, range(self.tap.num_layers)))
                    if own_gate:
                        m, gate_keys[:] = self._gate_means(r, instructions[i:i + batch_size] if fusion else None)
                        means.append(m)
                yield i, {l: r.features[l] for l in layers}

        if layout == "cache":
            cached = list(tower())
            source, groups = (lambda: iter(cached)), [[key] for key in stats]
        else:
            source, groups = tower, [list(stats)]
        scores, oof = {}, {}
        for group in groups:
            self._fit_group({key: stats[key] for key in group}, source, folds, k, scores, oof)
        self.afm.fit(sal)
        self.frame = None  # the frame gate: with at least 4 frames (each fold's complement fits a Gaussian)
        if not own_gate:
            self.frame = self._fit_gate(gate_reference, gate_instructions, batch_size, k)
        elif len(reference) >= 4:
            self.frame = FrameGate(self.fbl_layers + tuple(gate_keys))
            self.frame.fit(torch.cat(means, dim=1), folds)
        elif self.config.frame_gate:
            raise ValueError(f"the frame gate needs at least 4 reference frames, got {len(reference)}")
        self.fbl = stats[str(self.fbl_layer)][1]
        if self.config.fbl.extra_layers:
            self.fbl.attach({l: stats[str(l)][1] for l in self.config.fbl.extra_layers})
        self._fbls = {key: fbl for key, (l, fbl) in stats.items()}
        self.calibration = {"frames": int(len(reference)), "tokens": int(len(reference) * scores[str(layers[0])].shape[1]),
                            "seconds": time.perf_counter() - t0, "tower_sha256": self.tap.fingerprint(),
                            "fbl_layers": list(stats), "cross_fit_folds": int(k),
                            "memory": {"layout": layout, "peak_bytes_estimate": int(sizes[layout])}}
        if gate_reference is not None:  # the frame gate's own reference
            self.calibration["gate_frames"] = int(len(gate_reference))
        return self.calibration

    @torch.no_grad()
    def _fit_gate(self, frames: np.ndarray, instructions, batch_size: int, k: int) -> FrameGate:
        """The frame gate fitted on its own clean `frames` (N', H, W, 3), with their instructions
        for the fusion's part; frame i in fold i mod `k`, as the reference's."""
        frames = check_images(frames, self.tap.image_size)
        if len(frames) < 4:
            raise ValueError(f"the frame gate needs at least 4 reference frames, got {len(frames)}")
        if instructions is not None:
            instructions = check_instructions(instructions, len(frames))
        fusion = self._gate_fusion(instructions, "gate_instructions=...")
        means, keys = [], ()
        for i in range(0, len(frames), batch_size):
            r = self.tap.run(self.preprocess(frames[i:i + batch_size]), self.fbl_layers, ())
            m, keys = self._gate_means(r, instructions[i:i + batch_size] if fusion else None)
            means.append(m)
        gate = FrameGate(self.fbl_layers + tuple(keys))
        gate.fit(torch.cat(means, dim=1), np.arange(len(frames)) % k)
        return gate

    @property
    def reads_fusion(self) -> bool:
        """Whether the frame gate reads the policy's fusion states: ``frame_fusion`` True, or
        ``"auto"`` with a policy that has a fusion and a gate fitted on its states (calibrated
        with the reference frames' instructions, as ``bera calibrate`` does); else the tower's
        blocks alone."""
        c = self.config
        if not c.frame_gate or c.frame_fusion is False:
            return False
        if c.frame_fusion is True:
            return True
        return has_fusion(self.policy) and self.frame is not None and bool(self.frame.fusion_layers)

    def _gate_fusion(self, instructions, how: str) -> bool:
        """Whether the gate fits the fusion's states: `instructions` given and a policy with a
        fusion; refused with ``frame_fusion=True`` otherwise (`how`: how to give them)."""
        fusion = instructions is not None and has_fusion(self.policy)
        if self.config.frame_gate and self.config.frame_fusion is True and not fusion:
            raise ValueError("frame_fusion needs the reference frames' instructions and a policy with a fusion "
                             "(fuse / fusion_states); " + ("this policy has none" if instructions is not None else how))
        return fusion

    def _gate_means(self, r, instructions) -> tuple[torch.Tensor, list]:
        """One tapped pass `r` -> ((L, B, d) the frames' mean tokens at FBL's blocks, then, with
        `instructions`, the means of the fusion's states; the names of those states)."""
        means = frame_means(r.features, self.fbl_layers)
        if instructions is None:
            return means, []
        states = fused_readout(self.policy, r.output, instructions)[1]
        return torch.cat([means, frame_means(states, list(states))]), list(states)

    def _plan(self, reference, layers, stats, folds, strategy, max_bytes) -> tuple[str, dict]:
        """The calibration's memory layout (bera.defense.budget), from one frame's tapped shapes."""
        from bera.defense import budget

        probe = next(self._batches(reference[:1], 1, layers)).features
        need = [budget.Statistic(key, probe[l].shape[1] if fbl.config.per_position else 1, probe[l].shape[-1])
                for key, (l, fbl) in stats.items()]
        numbers = sum(int(probe[l][0].numel()) for l in layers)
        return budget.plan(need, folds, len(reference), numbers, strategy,
                           budget.default_budget() if max_bytes == -1 else max_bytes)

    @staticmethod
    def _fit_group(stats: dict, source, folds: np.ndarray, k: int, scores: dict, oof: dict) -> None:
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

    # --------------------------------------------------------------- analysis
    def localize(self, result, clock: Clock | None = None, deferred: bool = False) -> dict:
        """Masks (B, M) for one tapped pass: ``scores``, ``anom``, ``filter``, ``backdoor``, and
        ``nonfinite`` (B,) bool numpy: frames whose scores or AFM saliency hold NaN / Inf; on
        the clean shortcut also ``empty``, the very ``backdoor`` mask, known empty with every
        score finite. `deferred`: a chunk that FBL's upper bound (:meth:`FBL.bound_features`)
        already finds clean takes the shortcut with its exact ``scores`` a :class:`Deferred`,
        worked out only when read (DefendedPolicy's ``last_info``); the masks are the same.
        With ``frame_gate`` also ``frame_alarm`` (B,) bool numpy, the frames whose gate is open
        (:mod:`bera.defense.frame`; they act only where nothing is erased)."""
        loc = self._localize(result, clock, deferred)
        if self.config.frame_gate:
            clock = clock or Clock()
            with clock("frame_gate"):
                loc["frame_alarm"] = self.frame_alarm(result.features)
        return loc

    @property
    def gate_layers(self) -> tuple:
        """What the frame gate reads: its tower blocks, then the fusion's states with ``frame_fusion``."""
        if self.frame is None:
            raise RuntimeError("frame_gate needs a calibration with the frame gate: recalibrate (bera calibrate)")
        fusion = self.frame.fusion_layers
        return self.frame_layers + (fusion if self.reads_fusion else ())

    def frame_ratio(self, features: dict) -> np.ndarray:
        """features: layer -> (B, M, d) of one tapped pass (or the fusion's states, ``fusion.*``) ->
        (B,) the frame gate's score over its threshold, from the tower blocks or fusion states
        `features` holds (the threshold is the joint one over :attr:`gate_layers`, or with
        ``frame_joint=False`` the part's own: > 1 opens the gate)."""
        use = self.gate_layers
        held = [l for l in use if l in features]
        tau = self.frame.threshold(self.config.frame_alpha, use if self.config.frame_joint else held)
        return (self.frame.score(features, held) / max(tau, 1e-12)).cpu().numpy()

    def frame_alarm(self, features: dict, over: float = 1.0) -> np.ndarray:
        """features: layer -> (B, M, d) of one tapped pass -> (B,) bool, the frame gate open on the
        tower's blocks (:class:`bera.defense.frame.FrameGate`; the fusion's part, with
        ``frame_fusion``, is judged where the policy's action is made: ``DefendedPolicy``); `over`:
        open only over this multiple of the threshold (``frame_recheck_ratio`` on purified frames)."""
        return ~(self.frame_ratio(features) <= over)

    def _localize(self, result, clock: Clock | None = None, deferred: bool = False) -> dict:
        clock = clock or Clock()
        c = self.config
        feats = result.features[self.fbl_layer]
        b, m = feats.shape[:2]
        union = c.use_fbl and c.use_afm and c.combine == "union"
        shortcut = c.localization == "bera" and c.use_fbl and self.fbl.mu is not None and not union
        if shortcut and deferred:
            with clock("scores"):
                bound = self.fbl.bound_features(result.features)
                if bound is not None and self._clean_on_bound(bound, result.features):
                    features = result.features
                    return self._nothing(b, m, Deferred(b, lambda: self.fbl.score_features(features)), None)
        with clock("scores"):
            scores = self.fbl.score_features(result.features) if self.fbl.mu is not None else torch.zeros(b, m)
        if shortcut:
            clean, med = self._all_clean(scores)
            if clean:
                return self._nothing(b, m, scores, med)
        nonfinite = ~torch.isfinite(scores).all(dim=1).cpu().numpy()
        if c.localization == "random":
            gen = torch.Generator().manual_seed(c.seed)
            k = max(1, int(round(c.random_ratio * m)))
            pick = torch.zeros(b, m, dtype=torch.bool)
            for i in range(b):
                pick[i, torch.randperm(m, generator=gen)[:k]] = True
            return {"scores": scores, "anom": pick, "filter": pick, "backdoor": pick, "nonfinite": nonfinite}
        with clock("scores"):
            anom = self.fbl.anomalies(scores) if c.use_fbl else torch.ones(b, m, dtype=torch.bool)
        filt = torch.ones(b, m, dtype=torch.bool)
        if c.use_afm:
            todo = anom.any(dim=1).nonzero().flatten() if c.use_fbl and not union else torch.arange(b)
            filt = torch.zeros(b, m, dtype=torch.bool)
            if len(todo):
                with clock("afm"):
                    sal = self.afm.saliencies(result)[:, todo]
                    # (saliencies lie in [0, 1]: a sum is finite exactly when every term is)
                    nonfinite[todo.cpu().numpy()] |= ~torch.isfinite(sal.sum(dim=(0, 2))).cpu().numpy()
                    filt[todo] = dilate_mask(self.afm.filter(sal).cpu(), self.tap.grid, c.afm_dilate)
        backdoor = (anom.cpu() | filt) if union else (anom.cpu() & filt)
        return {"scores": scores, "anom": anom.cpu(), "filter": filt, "backdoor": backdoor, "nonfinite": nonfinite}

    @staticmethod
    def _nothing(b: int, m: int, scores, med) -> dict:
        """The clean shortcut's localization of `b` frames of `m` tokens: nothing flagged."""
        no = torch.zeros(b, m, dtype=torch.bool)  # one tensor for the three masks of nothing
        # "empty": this very mask is known empty and every score finite (DefendedPolicy's
        # shortcut); "frame_score": the lower medians, when the clean test worked them out
        return {"scores": scores, "anom": no, "filter": no, "backdoor": no, "nonfinite": np.zeros(b, bool),
                "empty": no, "frame_score": med}

    def _clean_on_bound(self, bound: torch.Tensor, features: dict) -> bool:
        """bound: (B, M) upper bounds of the chunk's scores -> whether the exact clean test passes,
        found from the bound, plus the exact scores of only the frames the bound leaves unsure
        (in a chunk of 32 clean frames, about one in four chunks has one). False when some frame
        may hold an anomalous token: the caller then scores the whole chunk, as without a bound."""
        if bound.numel() <= SMALL or len(bound) == 1:  # a step's few tokens (in Python), or one frame
            if self._all_clean(bound)[0]:
                return True
            if len(bound) == 1:
                return False
        else:  # the clean test's cheapest step; its may_hit is the one below (once a chunk)
            lo, hi = (float(v) for v in torch.aminmax(bound))
            if -math.inf < lo and hi <= self.fbl.hit_floor():  # (NaN fails both)
                return True
        unsure = ~torch.isfinite(bound).all(dim=1) | self.fbl.may_hit(bound)  # (B,): the rest pass on the bound
        if not bool(unsure.any()):
            return True
        if bool(unsure.all()):
            return False
        needed = (self.fbl.config.layer, *self.fbl.parts)
        return self._all_clean(self.fbl.score_features({l: features[l][unsure] for l in needed}))[0]

    def _all_clean(self, scores: torch.Tensor) -> tuple[bool, list | None]:
        """scores: (B, M) -> (True when every score is finite and FBL can flag no token on any
        frame (most clean frames), the frames' lower median scores when worked out on the way
        (a step's few tokens, in Python), else None). The cheapest test first: each tensor op
        costs tens of microseconds right after the tower's pass, on a path that runs every
        control step."""
        if scores.numel() <= SMALL:  # a closed-loop step: in Python (fbl.SMALL)
            rows = scores.tolist()  # (no detach: one tensor op less; tolist takes a graph's tensor too)
            if not all(math.isfinite(v) for r in rows for v in r):
                return False, None
            rows = [sorted(r) for r in rows]
            return not self.fbl.may_hit_sorted(rows), [r[(len(r) - 1) // 2] for r in rows]
        lo, hi = (float(v) for v in torch.aminmax(scores))  # NaN anywhere: both NaN, not clean
        if not (-math.inf < lo and hi < math.inf):
            return False, None
        return hi <= self.fbl.hit_floor() or not bool(self.fbl.may_hit(scores).any()), None

    def _erase(self, images: np.ndarray, result, loc: dict, clock: Clock | None = None, prior: FillPrior | None = None,
               streams=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(purified images (N, H, W, 3), pixel masks (N, H, W) 1 = erased, nonfinite (N,) bool,
        reused (N,) bool): frames whose reconstruction held NaN / Inf keep their input pixels and
        are flagged; with a temporal `prior` and `streams` (N ids), frames whose pixels under the
        mask match their stream's last reconstruction take its fill (``reused``), not the
        reconstructor's."""
        clock = clock or Clock()
        bad = np.zeros(len(images), bool)
        reused = np.zeros(len(images), bool)
        if not loc["backdoor"].any():  # nothing flagged (most clean frames): no mask to build
            return images.copy(), np.zeros(images.shape[:3], bool), bad, reused
        mask = dilate_mask(loc["backdoor"], self.tap.grid, self.config.dilate)
        pix = patch_to_pixel(mask, self.tap.grid, self.tap.patch_size)
        if self.config.band:  # rebuild the ring of patches around the mask, keep its band next to the mask
            mask = dilate_mask(mask, self.tap.grid, 1)
            pix = dilate_pixels(pix, self.config.band)
        out = images.copy()
        if prior is not None and streams is not None:
            with clock("temporal_prior"):
                reused, out = prior.reuse(streams, images, pix)
            mask = mask & ~torch.from_numpy(reused)[:, None]
        todo = mask.any(dim=1).nonzero().flatten()
        if not len(todo):
            return out, pix, bad, reused
        sel = todo.numpy()
        with clock("reconstructor"):
            if self.config.decoder:
                if self.reconstructor is None:
                    raise RuntimeError("erasing with the decoder needs a reconstructor (bera mae train), or decoder=False")
                dev = next(self.reconstructor.parameters()).device
                # every pixel of `pix` lies in a masked patch, and only those pixels are taken
                rec = self.reconstructor.predict_image(to_pixels(images[sel], dev), result.pooled[todo].to(dev), mask[todo].to(dev))
                finite = torch.isfinite(rec).flatten(1).all(dim=1).cpu().numpy()
                bad[sel[~finite]] = True
                good = sel[finite]
                if len(good):
                    out[good] = paste(images[good], rec[torch.from_numpy(finite)], pix[good])
            else:
                out[sel] = fill_pixels(images[sel], pix[sel], self.config.fill)
        return out, pix, bad, reused

    def _info(self, loc: dict, pix: np.ndarray, erased: np.ndarray | None = None) -> dict:
        """Per-frame info of one chunk: `pix` (N, H, W) 1 = erased; `erased` (N,) its any, when known."""
        scores = loc["scores"].cpu().numpy()
        return {
            "scores": scores, "frame_score": lower_median(scores),
            "I_anom": loc["anom"].numpy(), "I_filter": loc["filter"].numpy(), "I_backdoor": loc["backdoor"].numpy(),
            "pixel_mask": pix, "erased": pix.any(axis=(1, 2)) if erased is None else erased,
            "frame_alarm": loc.get("frame_alarm", np.zeros(len(scores), bool)),
        }

    # ---------------------------------------------------------- the interface
    @torch.no_grad()
    def purify(self, images, instructions=None, batch_size: int = 64, alarm: bool = False) -> tuple[np.ndarray, dict]:
        """Purified images (N, H, W, 3) uint8 and per-image info (scores, I_anom, I_filter,
        I_backdoor, pixel mask); with ``alarm=True`` (needs the instructions) also the
        counterfactual alarm's ``alarm``, ``backdoor_suspected``, ``alarm_reason``
        (:mod:`bera.defense.alarm`; it runs the policy on the erased frames, twice).

        Raises :class:`DefenseError` when a frame's FBL scores, AFM saliency or reconstruction
        is not finite (nothing is returned as purified that was not)."""
        images = check_images(images, self.tap.image_size)
        if instructions is not None:
            check_instructions(instructions, len(images))
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        _alarm.check_purify_request(self, alarm, instructions)
        self._check_ready()
        outs, infos = [], []
        for i in range(0, len(images), batch_size):
            chunk = images[i:i + batch_size]
            result = self.tap.run(self.preprocess(chunk), self.run_layers, self.afm.layers)
            loc = self.localize(result)
            if loc["nonfinite"].any():
                raise DefenseError(f"frame {i + int(np.flatnonzero(loc['nonfinite'])[0])}: non-finite FBL scores or AFM "
                                   "saliency; nothing purified")
            out, pix, bad, _ = self._erase(chunk, result, loc)
            if bad.any():
                raise DefenseError(f"frame {i + int(np.flatnonzero(bad)[0])}: non-finite reconstructed pixels; nothing purified")
            outs.append(out)
            infos.append(self._info(loc, pix))
            if alarm:
                infos[-1].update(_alarm.judge_purified(self, result, chunk, out, instructions[i:i + batch_size], pix.any(axis=(1, 2))))
        info = {k: np.concatenate([d[k] for d in infos]) for k in infos[0]}
        return np.concatenate(outs), info

    def wrap(self, policy=None, **fail_closed) -> DefendedPolicy:
        """The policy behind the defender, with the policy's own interface, failing closed.

        `fail_closed`: ``on_error`` ("hold" / "raise"), ``time_budget_s`` (per frame, None = off),
        ``safe_action`` (D,) (see :class:`bera.defense.defended.FailClosedConfig`).
        """
        return DefendedPolicy(self, policy or self.policy, **fail_closed)

    def _check_ready(self) -> None:
        if self.config.localization == "bera" and not self.fbl.calibrated:
            raise RuntimeError("calibrate() the defender (or load a calibration) before purifying")

    # ------------------------------------------------------------ persistence
    def save(self, folder: str) -> None:
        """Calibration artifact: ``calibration.safetensors`` + ``calibration.json``."""
        self._check_ready()
        tensors, f_fbl = {}, {}
        for key, f in getattr(self, "_fbls", {str(self.fbl_layer): self.fbl}).items():
            t, fields = f.state(prefix=f"fbl.{key}")
            tensors.update(t)
            f_fbl[str(key)] = fields
        t_afm, f_afm = self.afm.state()
        doc = {"format": "bera-calibration", "bera_version": _bera.__version__, "config": self.config.to_dict(),
               "fbl": f_fbl, "afm": f_afm, "calibration": self.calibration, "tower_sha256": self.tap.fingerprint()}
        if self.alarm is not None:  # the counterfactual alarm (bera.defense.alarm)
            t_alarm, doc["alarm"] = self.alarm.state()
            t_afm = {**t_afm, **t_alarm}
        if self.frame is not None:  # the frame gate (bera.defense.frame)
            t_frame, doc["frame"] = self.frame.state()
            t_afm = {**t_afm, **t_frame}
        write_artifact(folder, "calibration.json", "calibration.safetensors", doc, {**tensors, **t_afm})

    @classmethod
    def load(cls, folder: str, policy, reconstructor: Reconstructor | None = None, config: BeraConfig | None = None,
             preprocess=None) -> "BeraDefender":
        """Load a calibration made for `policy`'s vision tower (refused for any other tower).

        `config` may override the switches and rules (ablations); FBL's layer, eps and statistics
        type are fixed by the calibration.
        """
        doc, tensors = read_artifact(folder, "calibration.json", "calibration.safetensors", "bera-calibration")
        where = os.path.join(folder, "calibration.json")
        for k, kind in (("config", dict), ("fbl", dict), ("tower_sha256", str)):
            if not isinstance(doc.get(k), kind):
                raise ValueError(f"{where}: {k!r} is missing or not a {kind.__name__}")
        try:
            cfg = config or BeraConfig.from_dict(doc["config"])
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"{where} has a bad 'config': {type(err).__name__}: {err}") from None
        try:
            d = cls(policy, reconstructor, cfg, preprocess)
        except ValueError as err:  # e.g. a layer the tower does not have
            raise ValueError(f"{where}: its config does not fit this model: {err}") from None
        if d.tap.fingerprint() != doc["tower_sha256"]:
            raise ValueError(f"calibration {folder} was made on a different vision tower "
                             f"({doc['tower_sha256'][:12]} != {d.tap.fingerprint()[:12]}); recalibrate for this model")
        _check_calibration(where, doc, tensors, d.tap)
        cfg = d.config  # extra_layers "all" resolved for this tower
        key = _stats_key(doc["fbl"], cfg.fbl.layer, cfg.fbl.per_position, folder)
        try:
            d.fbl = FBL.from_state(tensors, doc["fbl"][key], cfg.fbl, prefix=f"fbl.{key}")
            parts, keys = {}, {key: d.fbl}
            for extra in cfg.fbl.extra_layers:
                k = _stats_key(doc["fbl"], extra, cfg.fbl.per_position, folder)
                parts[extra] = keys[k] = FBL.from_state(tensors, doc["fbl"][k], replace(cfg.fbl, layer=extra, extra_layers=()),
                                                        prefix=f"fbl.{k}")
            if parts:
                d.fbl.attach(parts)
            d._fbls = keys
            d.afm = AFM(cfg.afm, d.tap.num_layers)
        except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as err:
            raise ValueError(f"{where}: FBL / AFM state does not load: {type(err).__name__}: {err}") from None
        d.afm.clean_mean = tensors.get("afm.clean_mean")
        d.calibration = doc.get("calibration", {})
        d.alarm, d.alarm_note = _alarm.load_state(doc, tensors, where, getattr(getattr(policy, "config", None), "dof", None))
        if isinstance(doc.get("frame"), dict):
            try:
                d.frame = FrameGate.from_state(tensors, doc["frame"])
            except (KeyError, TypeError, ValueError) as err:
                raise ValueError(f"{where}: the frame gate's state does not load: {type(err).__name__}: {err}") from None
        if cfg.frame_gate and (d.frame is None or any(l not in d.frame.layers for l in d.frame_layers)):
            raise ValueError(f"{where} has no frame gate for blocks {list(d.frame_layers)} (a calibration made before it, "
                             "or for other blocks): recalibrate (bera calibrate) to use frame_gate")
        if cfg.frame_gate and cfg.frame_fusion is True and not d.frame.fusion_layers:
            raise ValueError(f"{where} has no fusion states in its frame gate (calibrated without instructions, or "
                             "before them): recalibrate (bera calibrate reads the instructions from the data) to use frame_fusion")
        return d


def _stats_key(fbl_doc: dict, layer, per_position: bool, folder: str) -> str:
    """The calibration's key of FBL statistics at `layer` of the wanted type: ``"<layer>"``, or
    the global companion ``"<layer>/global"`` a per-position calibration stores at block 0 and the
    final layer."""
    for key in (str(layer), f"{layer}{GLOBAL_SUFFIX}"):
        fields = fbl_doc.get(key)
        if isinstance(fields, dict) and isinstance(fields.get("config"), dict) \
                and bool(fields["config"].get("per_position")) == bool(per_position):
            return key
    kind = "per-position" if per_position else "global"
    raise ValueError(f"calibration {folder} has no {kind} FBL statistics at layer {layer!r} (it has {sorted(fbl_doc)}); "
                     f"recalibrate")


def _check_calibration(where: str, doc: dict, tensors: dict, tap) -> None:
    """Refuse a calibration whose tensors disagree with its JSON or with the tower's geometry
    (names, shapes, frame counts) or hold NaN / Inf; `where` names the JSON in the message."""
    m, depth = tap.grid[0] * tap.grid[1], tap.num_layers
    width = getattr(getattr(tap, "model", None), "embed_dim", None)
    if "afm.clean_mean" not in tensors:
        raise ValueError(f"{where}: the tensors lack afm.clean_mean (AFM's clean saliency); recalibrate")
    expected = {"afm.clean_mean"} | ({k for k in tensors if k.startswith("alarm.")} if "alarm" in doc else set())
    frames = doc.get("calibration", {}).get("frames") if isinstance(doc.get("calibration"), dict) else None
    if isinstance(doc.get("frame"), dict):  # the frame gate (shapes checked by FrameGate.from_state)
        missing = sorted({"frame.mu", "frame.prec", "frame.oof"} - set(tensors))
        if missing:
            raise ValueError(f"{where} lists the frame gate, but the tensors lack {missing}")
        expected |= {"frame.mu", "frame.prec", "frame.oof"}
        gate_frames = doc["calibration"].get("gate_frames", frames) if frames is not None else None  # its own reference
        if gate_frames is not None and tensors["frame.oof"].shape[0] != gate_frames:
            raise ValueError(f"{where} records {gate_frames} frame gate frames, frame.oof holds {tensors['frame.oof'].shape[0]}")
    for layer, fields in doc["fbl"].items():
        pre = f"fbl.{layer}"
        names = {f"{pre}.{t}": t for t in ("mu", "prec", "ref_scores")}
        missing = sorted(set(names) - set(tensors))
        if missing:
            raise ValueError(f"{where} lists FBL layer {layer}, but the tensors lack {missing}")
        expected |= set(names)
        if isinstance(fields, dict) and fields.get("oof_scores") and f"{pre}.oof_scores" not in tensors:
            raise ValueError(f"{where} records out-of-fold scores for FBL layer {layer}, but the tensors lack {pre}.oof_scores")
        if f"{pre}.oof_scores" in tensors:  # out-of-fold scores (cross-fitted thresholds; absent in old calibrations)
            if tuple(tensors[f"{pre}.oof_scores"].shape) != tuple(tensors[f"{pre}.ref_scores"].shape):
                raise ValueError(f"{where}: {pre}.oof_scores has shape {tuple(tensors[f'{pre}.oof_scores'].shape)}, "
                                 f"not that of {pre}.ref_scores {tuple(tensors[f'{pre}.ref_scores'].shape)}")
            expected.add(f"{pre}.oof_scores")
        try:
            per_pos = bool(fields["config"]["per_position"])
        except (KeyError, TypeError) as err:
            raise ValueError(f"{where}: fbl.{layer} has no config.per_position ({type(err).__name__}: {err})") from None
        mu, prec, ref = (tensors[f"{pre}.{t}"] for t in ("mu", "prec", "ref_scores"))
        p = m if per_pos else 1
        if mu.ndim != 2 or mu.shape[0] != p or (width is not None and mu.shape[1] != width):
            raise ValueError(f"{where}: {pre}.mu has shape {tuple(mu.shape)}, the JSON (per_position={per_pos}) and the "
                             f"tower ({m} tokens of width {width}) need ({p}, {width or 'd'})")
        q = 1 if fields["config"].get("shared_cov") else p  # shared_cov: one pooled precision per block
        d = mu.shape[1]  # (q, d, d), or (q, d (d + 1) / 2) packed (fbl.pack_precision) when q > 1
        if tuple(prec.shape) != (q, d, d) and not (q > 1 and tuple(prec.shape) == (q, d * (d + 1) // 2)):
            raise ValueError(f"{where}: {pre}.prec has shape {tuple(prec.shape)}, expected {(q, d, d)}"
                             + (f" or packed {(q, d * (d + 1) // 2)}" if q > 1 else ""))
        if ref.ndim != 2 or ref.shape[1] != m or ref.shape[0] < 1:
            raise ValueError(f"{where}: {pre}.ref_scores has shape {tuple(ref.shape)}, expected (frames, {m})")
        if frames is not None and ref.shape[0] != frames:
            raise ValueError(f"{where} records {frames} calibration frames, {pre}.ref_scores holds {ref.shape[0]}")
    if tuple(tensors["afm.clean_mean"].shape) != (depth, m):
        raise ValueError(f"{where}: afm.clean_mean has shape {tuple(tensors['afm.clean_mean'].shape)}, the tower needs "
                         f"({depth}, {m})")
    extra = sorted(set(tensors) - expected)
    if extra:
        raise ValueError(f"{where} does not describe the tensors {extra[:5]}")
    for k in sorted(expected):
        t = tensors[k]
        if not t.is_floating_point() or not torch.isfinite(t).all():
            raise ValueError(f"{where}: tensor {k} is not finite floating point")


def _frame_layers(layers: tuple, which: str) -> tuple:
    """The frame gate's blocks among FBL's `layers` (block indices, perhaps the final layer):
    "all", the deeper half of them ("deep", in depth order, the final layer deepest) or the deepest ("last")."""
    order = sorted(layers, key=lambda l: (l == FINAL, l if l != FINAL else 0))
    if which == "all":
        return tuple(order)
    return tuple(order[len(order) // 2:]) if which == "deep" else (order[-1],)
