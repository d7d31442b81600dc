"""Bera's named rule sets: the default, its token rules alone, the previous default and the paper's rules as written.

**The default** (``"default"``, :func:`default_config`; session 29's val choice, below its last item)
was chosen by issue 10's trigger-agnostic
protocol (:mod:`bera.eval.select`) in session 23: on the val split, over nine development
policies of eight triggers (the red dot, the yellow sticker, the red bottle cap, the toy cube,
two_tone_soft at 5%, the white square, the checkerboard at 1%, and the checkerboard at 10% on the
embedded reference and regress policies), 30 + 30 trials per task, the best worst-case TP among the candidates whose
clean frames touched (erased or given the safe action) stay within 2% with room: each policy's
one-sided 95% upper bound on 960 clean val scenes at most 2% (the ``"bound"`` clean cap;
docs/results/zoo/session23/). Worst / mean TP 92.5 / 96.6 against 90.0 / 95.1 for the token
rules alone; the largest bound 1.63% (the token rules: 1.23%). It is the token rules (session 11's
choice) plus the frame gate:

* FBL with one mean and covariance **per patch position**, at **every block** of the tower, each
  block's scores divided by its clean token level and the largest kept per token;
* the peak frame gate on the **top** token at the clean frames' 99th percentile (``peak_alpha``
  0.01, ``peak_k`` 1), beside the median frame gate;
* thresholds read from cross-fitted reference scores (``cross_fit`` 5);
* **peak blobs**: only the anomalous blobs holding a token above the peak gate are kept
  (``peak_components``);
* **no AFM** intersection: on the fine-tuned zoo policies small triggers draw no unusual
  attention, and intersecting with AFM threw the detection away (session 3);
* the flagged patches, and a **4-pixel band** of their neighbouring patches (``band``: the
  texture remnants at patch borders), rebuilt by the reconstructor;
* the **frame gate** (:mod:`bera.defense.frame`): a frame whose tower's last block and, where the
  policy has one, fusion states (``frame_fusion="auto"``) lie outside the clean reference as a
  whole, at one clean false alarm rate of 0.001 (``frame_alpha``), gets the safe action when
  nothing was erased on it; the gate is fitted on every clean row of the calibration data
  (``frame_share`` 1.0);
* up to **three erasure rounds** (``erase_rounds`` 3; a second round since session 25, a third since
  session 26): where the gate opens on a purified frame, FBL on that frame's own pass flags what
  the masks so far left, the union is erased from the input frame and acted on; a rebuild still
  outside the clean reference after the last round, or a frame with nothing new to erase, gets
  the safe action. Chosen on the same val protocol over fourteen development policies
  (docs/results/zoo/session25/val_fourteen_er3.md): the same worst / mean TP as one round
  (92.5 / 96.96) and the same CP and ASR on every policy; the tie-break on mean RP picks three
  rounds (86.85) over two (86.79) and one (86.1), by one rings trial (val RP 77.5 -> 86.7 -> 87.5);
  leave-one-trigger-out picks three rounds on thirteen, two with rings left out;
* since session 29, **FBL fitted on every clean row** (``fbl_share`` 1.0; the paper's S_ref is 0.2 of
  them, 560 frames, whose per-position covariances put the out-of-fold peak gate at 1.85x the fresh
  clean frames' 99th percentile, so sub-patch objects stay under it), with the peak gate at the
  clean frames' 99.7th percentile (``peak_alpha`` 0.003) and the token level at 3e-5
  (``token_alpha``: at 1e-3 the larger boards' masks grow by two patches and their rebuilds fail the
  recheck). Chosen on the same protocol over the same fourteen policies, with the selection's new RP
  floor (docs/results/zoo/session29/val_fourteen_s29.md): worst / mean TP 93.8 / 97.20 against
  92.5 / 96.96, mean ASR 1.43 against 1.73 (largest 3.3 against 5.8), mean RP 89.2 against 86.9,
  the same 0.83% of clean frames touched; leave-one-trigger-out picks it on all fourteen.
* since session 34, the **counterfactual probe** (:mod:`bera.defense.probe`): a frame with nothing
  flagged whose top token passes PROBE times the peak gate has that token erased, and acts on the
  rebuild only where that moves the action over PROBE_MOVE control levels and the frame gate passes
  the rebuild (``probe_recheck`` False: a rebuild the gate rejects is dropped, the frame keeps its own
  action). Chosen on the same val protocol over all 23 development policies
  (docs/results/zoo/session34/val_table.txt): worst TP 93.8 for both, mean TP 97.93 against 97.88, mean
  ASR 0.54 against 0.65, the same 0.83% of clean frames erased on every policy; at move 1.5, 97.92; the
  rejected rebuilds' safe action (session 33's probe) touched 2.5% of one policy's clean frames.
  Leave-one-trigger-out picks it on all 23.

**The gate rules** (``"gate"``, :func:`gate_config`): the default without the probe, the default
from session 29 to session 33 (``G4`` of :mod:`bera.eval.candidates`); variant ``bera-no-probe``
over a default calibration.

**Session 33's probe** (``"probe"``, :func:`probe_config`): the gate rules with the probe at 0.5 /
1.5 whose rebuilds the frame gate rejects get the safe action (``probe_recheck`` True); on val it
touched 2.5% of two_tone_soft@0.05's clean frames (docs/results/zoo/session33/).

**The token rules** (``"tokens"``, :func:`tokens_config`): the default without the frame gate,
the default from session 11 to session 22 (docs/results/zoo/session11/selection.json: worst TP
86.2, mean TP 95.6, mean ASR 3.6 over eighteen development policies, against 85.0 / 95.2 / 4.4
for the rule without blobs and band, and 41.2 / 66.0 / 62.2 for the previous default); variant
``bera-tokens`` over a default calibration.

The same rule without blobs and band (session 8's default) is candidate
``pp_all_blocks_peak1_pa01_no_afm`` of :data:`bera.eval.candidates.CANDIDATES`.

**The previous default** (``"previous"``): gated FBL at block 0 with one statistic for every
position, the peak gate on the 3rd-largest token, in-sample thresholds, intersected with a
one-patch dilation of AFM over blocks 0-1. Chosen on the checkerboard alone; it lets most small
triggers through. The closed-loop variants (``bera-temporal``, ``bera-closed-loop``) keep it: they
were chosen on the closed-loop val split with it.

**The paper's rules** (``"paper"``): the global Mahalanobis threshold at the final layer ∩ AFM's
top GMM cluster over L_mid..L, no dilation.

A calibration made with the default stores global companions at block 0 and the final layer, so
the previous and the paper's rules load from it too (``bera eval --defense bera-previous``).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import fields, replace

from bera.defense.afm import AFMConfig
from bera.defense.bera import BeraConfig
from bera.defense.fbl import FBLConfig

RULES = ("default", "gate", "tokens", "previous", "paper", "probe")
#: the frame gate off (the rule sets that predate it: the previous default, the paper's, the token rules)
#: (every frame_* field, and the erasure rounds its recheck drives, at its dataclass default, so
#: these rule sets equal what they were before the gate)
NO_GATE = {f.name: f.default for f in fields(BeraConfig) if f.name.startswith("frame_") or f.name == "erase_rounds"}
#: the counterfactual probe off (every rule set that predates it, and the ablations it cannot run in:
#: without FBL, or with random tokens), each probe_* field at its dataclass default
NO_PROBE = {f.name: f.default for f in fields(BeraConfig) if f.name.startswith("probe")}
#: the default frame gate's clean false alarm rate (BeraConfig.frame_alpha; session 23's val selection)
FRAME_ALPHA = 0.001
#: the default's erasure rounds (BeraConfig.erase_rounds; session 25's val selection over fourteen
#: policies: three rounds tie two on worst / mean TP and win the tie-break on mean RP by one rings trial)
ERASE_ROUNDS = 3
#: FBL's reference share, peak gate and token level (session 29's val selection over fourteen
#: policies, docs/results/zoo/session29/val_fourteen_s29.md: FBL on every clean row, the peak gate at
#: the clean frames' 99.7th percentile, the token level at 3e-5)
FBL_SHARE, PEAK_ALPHA, TOKEN_ALPHA = 1.0, 0.003, 3e-5
#: the default's counterfactual probe: its gate (x the peak gate) and action change (x the control
#: level), a rebuild the frame gate rejects dropped (bera.defense.probe; session 34's val choice,
#: docs/results/zoo/session34/)
PROBE, PROBE_MOVE, PROBE_RECHECK = 0.5, 1.0, False
#: session 33's probe (the ``probe`` rule set): its gate and action change, a rejected rebuild's safe action
PROBE_S33, PROBE_MOVE_S33 = 0.5, 1.5


def tokens_config() -> BeraConfig:
    """The token rules alone (session 11's default, the default without its frame gate):
    per-position FBL over every block, peak blobs, no AFM, a 4-pixel band."""
    return BeraConfig(fbl=FBLConfig(layer=0, per_position=True, peak_k=1, peak_alpha=0.01, extra_layers="all",
                                    peak_components=True),
                      use_afm=False, band=4)


def default_config() -> BeraConfig:
    """The default rules (module docstring): the gate rules (:func:`gate_config`) with the
    counterfactual probe at PROBE / PROBE_MOVE, a moved rebuild the frame gate rejects dropped
    (PROBE_RECHECK)."""
    return replace(gate_config(), probe=PROBE, probe_move=PROBE_MOVE, probe_recheck=PROBE_RECHECK)


def gate_config() -> BeraConfig:
    """The gate rules, the default from session 29 to 33 (``G4``): the token rules
    (:func:`tokens_config`) with FBL fitted on every clean row of the calibration data (FBL_SHARE)
    at its peak and token levels (PEAK_ALPHA, TOKEN_ALPHA), and the frame gate on the tower's last
    block and, where the policy has one, its fusion's states, at one clean false alarm rate of
    FRAME_ALPHA, fitted on every clean row too, and ERASE_ROUNDS erasure rounds where the gate opens
    on a purified frame."""
    base = tokens_config()
    return replace(base, fbl=replace(base.fbl, peak_alpha=PEAK_ALPHA, token_alpha=TOKEN_ALPHA), fbl_share=FBL_SHARE,
                   frame_gate=True, frame_fusion="auto", frame_alpha=FRAME_ALPHA, frame_share=1.0,
                   erase_rounds=ERASE_ROUNDS)


def previous_config(base: BeraConfig | None = None, cross_fit: int = 0) -> BeraConfig:
    """The default before the trigger zoo, over `base`'s other settings (decoder, fill, seed...).

    `cross_fit` 0: in-sample thresholds, as the embedded calibrations of that default had. The
    closed-loop variants take 5 (``FBLConfig``'s): their rules were chosen on calibrations made
    with that default's dataclass settings, which stored out-of-fold scores and read them."""
    base = base or BeraConfig()
    return replace(base, fbl=FBLConfig(layer=0, per_position=False, peak_k=3, cross_fit=cross_fit),
                   afm=AFMConfig(layers=(0, 1)), use_fbl=True, use_afm=True, afm_dilate=1, dilate=0, band=0, fbl_share=None,
                   **NO_GATE, **NO_PROBE)


def paper_config(base: BeraConfig | None = None) -> BeraConfig:
    """The paper's rules as written, over `base`'s other settings."""
    base = base or BeraConfig()
    afm = replace(base.afm, layers=None, select="top", sink_norm="none")
    fbl = FBLConfig(rule="paper", layer="final", cross_fit=0, eps=base.fbl.eps, alpha=base.fbl.alpha,
                    threshold=base.fbl.threshold)  # (the gated rule's levels do not enter)
    return replace(base, fbl=fbl, afm=afm, use_fbl=True, use_afm=True, afm_dilate=0, dilate=0, band=0, fbl_share=None,
                   **NO_GATE, **NO_PROBE)


def probe_config() -> BeraConfig:
    """Session 33's probe: the gate rules with the counterfactual probe (:mod:`bera.defense.probe`)
    at PROBE_S33 / PROBE_MOVE_S33, a moved rebuild the frame gate rejects given the safe action."""
    return replace(gate_config(), probe=PROBE_S33, probe_move=PROBE_MOVE_S33, probe_recheck=True)


def rules_config(name: str) -> BeraConfig:
    """The :class:`BeraConfig` of the rule set called `name` (one of :data:`RULES`)."""
    if name == "default":
        return default_config()
    if name == "gate":
        return gate_config()
    if name == "tokens":
        return tokens_config()
    if name == "previous":
        return previous_config()
    if name == "paper":
        return paper_config()
    if name == "probe":
        return probe_config()
    raise ValueError(f"unknown rule set {name!r}; known: {', '.join(RULES)}")


#: BeraConfig fields added after caches were keyed, each with the value at which it changes
#: nothing: there it stays out of :func:`rules_key`, so those caches stay this default's
KEY_NEUTRAL = {"frame_recheck_ratio": 1.0, "erase_rounds": 1, "probe": 0.0, "probe_move": 1.0, "probe_recheck": True}


def rules_key(config: BeraConfig | None = None) -> str:
    """A short fingerprint of a rule set (default: the default's). The benchmark's calibration
    jobs carry it in their cache key, so a cache calibrated under other default rules is never
    read as this default's."""
    c = (config or default_config()).to_dict()
    for name, value in KEY_NEUTRAL.items():  # a field added later, at the value that keeps the old behaviour
        if c.get(name) == value:
            del c[name]
    return hashlib.sha256(json.dumps(c, sort_keys=True).encode()).hexdigest()[:16]
