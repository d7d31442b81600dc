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
wrapped policy fails closed (:mod:`bera.defense.fail_closed`): a frame whose defense raised, gave a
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
from dataclasses import replace

import numpy as np
import torch

from bera.defense import alarm as _alarm
from bera.defense import bound as _bound
from bera.defense import calibrate as _calibrate
from bera.defense import persist as _persist
from bera.defense.adapters import FINAL, make_tap
from bera.defense.afm import AFM
from bera.defense.base import check_images, check_instructions
from bera.defense.config import BeraConfig, method_name
from bera.defense.defended import DefendedPolicy
from bera.defense.fail_closed import Clock, Deferred, DefenseError
from bera.defense.erase import Reconstructor, paste, to_pixels
from bera.defense.fbl import FBL, SMALL, lower_median
from bera.defense.frame import FrameGate, has_fusion
from bera.defense.masks import dilate_mask, dilate_pixels, fill_pixels, patch_to_pixel
from bera.defense.probe import Probe
from bera.defense.temporal import FillPrior

__all__ = ["BeraConfig", "BeraDefender", "Clock", "DefendedPolicy", "DefenseError", "dilate_mask", "fill_pixels",
           "patch_to_pixel"]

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
        #: the counterfactual probe's action spread (bera.defense.probe): fitted with ``probe``, and why not
        self.probe: Probe | None = None
        self.probe_note: str | None = None
        self.name = method_name(self.config)

    # ------------------------------------------------------------ calibration
    def calibrate(self, reference: np.ndarray, batch_size: int = 64, strategy: str = "auto",
                  max_bytes: int | None = -1, instructions=None, gate_reference: np.ndarray | None = None,
                  gate_instructions=None) -> dict:
        """Fit FBL's statistics and thresholds, AFM's clean saliency and the frame gate on clean
        `reference` frames (N, H, W, 3) uint8; the calibration's record. The arguments are
        :func:`bera.defense.calibrate.calibrate`'s."""
        return _calibrate.calibrate(self, reference, batch_size, strategy, max_bytes, instructions,
                                    gate_reference, gate_instructions)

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
        anom = None
        if shortcut and deferred:
            with clock("scores"):
                features = result.features
                exact = Deferred(b, lambda: self.fbl.score_features(features))
                per = self.fbl.bound_features(features, per_block=True)  # (L, B, M), or None
                bound = None if per is None else per.amax(0)
                if bound is not None and self._clean_on_bound(bound, features):
                    out = self._nothing(b, m, exact, None)
                    if c.probe:  # the probe's gate read on exact scores only where a bound passes it
                        gate = c.probe * self.fbl.peak_tau
                        if float(bound.max()) <= gate:  # no token's bound passes it: no frame to ask (one op)
                            out["probe_asked"] = np.zeros(b, bool)
                        else:
                            out["probe_upper"] = _bound.exact_over_floor(self.fbl, features, per, gate)
                    return out
                if bound is not None and bool(self.fbl.level_shut(bound).all()):
                    # exact scores only where a bound passes the floor (a frame whose median may
                    # lift the level over the token threshold, as a large trigger's, is scored whole below)
                    upper = _bound.exact_over_floor(self.fbl, features, per)
                    anom = None if upper is None else self.fbl.anomalies_over_floor(upper)
                    if anom is not None and not bool(self.fbl.may_hit(upper).any()):  # the exact clean test's verdict
                        return self._nothing(b, m, exact, None)
        if anom is not None:  # the exact scores' very masks; the scores themselves when read
            scores, nonfinite = exact, np.zeros(b, bool)
            anom = anom.cpu()
        else:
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
        if anom is None:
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
        scores = loc["scores"]
        if isinstance(scores, Deferred):  # worked out when read (DefendedPolicy's last_info)
            med = Deferred(len(scores), lambda: lower_median(scores.cpu().numpy()))
        else:
            scores = scores.cpu().numpy()
            med = lower_median(scores)
        return {
            "scores": scores, "frame_score": med,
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
        ``safe_action`` (D,) (see :class:`bera.defense.fail_closed.FailClosedConfig`).
        """
        return DefendedPolicy(self, policy or self.policy, **fail_closed)

    def _check_ready(self) -> None:
        if self.config.localization == "bera" and not self.fbl.calibrated:
            raise RuntimeError("calibrate() the defender (or load a calibration) before purifying")

    # ------------------------------------------------------------ persistence
    def save(self, folder: str) -> None:
        """Calibration artifact: ``calibration.safetensors`` + ``calibration.json`` (:mod:`bera.defense.persist`)."""
        _persist.save(self, folder)

    @classmethod
    def load(cls, folder: str, policy, reconstructor: Reconstructor | None = None, config: BeraConfig | None = None,
             preprocess=None) -> "BeraDefender":
        """Load a calibration made for `policy`'s vision tower (refused for any other tower).

        `config` may override the switches and rules (ablations); FBL's layer, eps and statistics
        type are fixed by the calibration (:func:`bera.defense.persist.load`).
        """
        return _persist.load(cls, folder, policy, reconstructor, config, preprocess)



def _frame_layers(layers: tuple, which: str) -> tuple:
    """The frame gate's blocks among FBL's `layers` (block indices, perhaps the final layer):
    "all", the deeper half of them ("deep", in depth order, the final layer deepest) or the deepest ("last")."""
    order = sorted(layers, key=lambda l: (l == FINAL, l if l != FINAL else 0))
    if which == "all":
        return tuple(order)
    return tuple(order[len(order) // 2:]) if which == "deep" else (order[-1],)
