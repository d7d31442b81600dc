"""The candidate rules a selection compares (:mod:`bera.eval.select`): name -> overrides of
:class:`bera.defense.config.BeraConfig`, and :func:`candidate_config`, the config a name stands for.

The names spell their rules (``pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er3``:
per-position FBL over every block, the peak gate on the top token at 0.01, peak blobs, no AFM, a
4-pixel band, the frame gate on the last block and the fusion at alpha 0.001 fitted on every clean
row, up to three erasure rounds). :data:`CANDIDATES` is the zoo's selection list. The other tables
(against the adaptive attacks; the frame gate with its fusion part, recheck variants and erasure rounds) stay out of
it, so its jobs and cache keys do not change; they are named for ``--candidates``, and
:data:`ALL_CANDIDATES` holds every name.
"""

from __future__ import annotations

from dataclasses import replace


def _fbl_alone(peak_alpha: float, blobs: bool = False, shared_cov: bool = False, rank: int = 0) -> dict:
    """A candidate without AFM: per-position statistics over every block, the peak gate on the top
    token at the clean frames' (1 - peak_alpha) quantile, optionally peak blobs; `shared_cov`:
    per-position means with one pooled covariance per block (FBLConfig.shared_cov); `rank`: each
    position's precision cut to its `rank` leading directions (FBLConfig.rank)."""
    fbl = {"layer": 0, "per_position": True, "peak_k": 1, "peak_alpha": peak_alpha, "extra_layers": (1, 2, 3, 4, 5)}
    return {"fbl": {**fbl, **({"peak_components": True} if blobs else {}), **({"shared_cov": True} if shared_cov else {}),
                    **({"rank": rank} if rank else {})},
            "use_afm": False}


def _add(table: dict, new: dict) -> None:
    """Add the candidates `new` to `table`; a name already there is an error (a grid that spells a
    name twice would overwrite it silently)."""
    twice = sorted(set(table) & set(new))
    if twice:
        raise ValueError(f"candidate names defined twice: {twice}")
    table.update(new)


#: Candidate rules: name -> overrides of the base :class:`BeraConfig` (``fbl`` / ``afm``: dicts).
CANDIDATES = {
    # the default before the zoo, chosen on the checkerboard alone
    "previous": {"fbl": {"layer": 0, "per_position": False, "peak_k": 3, "cross_fit": 0}, "afm": {"layers": (0, 1)}},
    # the same rules with cross-fitted thresholds (every candidate below has them: fbl.py)
    "previous_xfit": {"fbl": {"layer": 0, "per_position": False, "peak_k": 3}, "afm": {"layers": (0, 1)}},
    # rule_probe.py's lead on the red bottle cap: per-position statistics, peak gate on the top token,
    # AFM over every block
    "pp_peak1_afm_all": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1}, "afm": {"layers": "all"}},
    "pp_peak1_afm_all_insample": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1, "cross_fit": 0},
                                  "afm": {"layers": "all"}},
    "pp_peak1_afm01": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1}, "afm": {"layers": (0, 1)}},
    "peak1_afm_all": {"fbl": {"layer": 0, "per_position": False, "peak_k": 1}, "afm": {"layers": "all"}},
    "pp_peak3_afm_all": {"fbl": {"layer": 0, "per_position": True, "peak_k": 3}, "afm": {"layers": "all"}},
    "pp_peak1_no_afm": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1}, "use_afm": False},
    "pp_peak1_afm_all_x1.5": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1},
                              "afm": {"layers": "all", "above": 1.5}},
    "pp_l1_peak1_afm_all": {"fbl": {"layer": 1, "per_position": True, "peak_k": 1}, "afm": {"layers": "all"}},
    # FBL over every block of a 6-block tower, each normalized by its clean level (the cap's signal is deep)
    "pp_all_blocks_peak1_afm_all": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1, "extra_layers": (1, 2, 3, 4, 5)},
                                    "afm": {"layers": "all"}},
    # the same with the peak gate at the clean frames' 99th percentile instead of the 99.9th
    # (an erase probe on the red bottle cap's val frames: triggered frames erased 85.0% -> 92.5%,
    # clean 0.0% both)
    "pp_all_blocks_peak1_pa01_afm_all": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1, "peak_alpha": 0.01,
                                                 "extra_layers": (1, 2, 3, 4, 5)}, "afm": {"layers": "all"}},
    # the same with a stricter token level: on the regress policy's triggered val frames the rule above
    # erases 11.8 patches per frame against 7.9 for the previous default (a 10% board covers ~6.4)
    "pp_all_blocks_peak1_pa01_ta1e-4_afm_all": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1, "peak_alpha": 0.01,
                                                        "token_alpha": 1e-4, "extra_layers": (1, 2, 3, 4, 5)},
                                                "afm": {"layers": "all"}},
    "pp_all_blocks_peak1_pa01_ta3e-4_afm_all": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1, "peak_alpha": 0.01,
                                                        "token_alpha": 3e-4, "extra_layers": (1, 2, 3, 4, 5)},
                                                "afm": {"layers": "all"}},
    # the same, keeping only the anomalous blobs that hold a token above the peak gate (fbl.peak_blobs):
    # on the regress policy the rule above erases scattered patches beyond the board
    "pp_all_blocks_peak1_pa01_blobs_afm_all": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1, "peak_alpha": 0.01,
                                                       "peak_components": True, "extra_layers": (1, 2, 3, 4, 5)},
                                               "afm": {"layers": "all"}},
    # FBL alone (no AFM intersection): on the zoo's fine-tuned red bottle cap policy FBL's top token is
    # the cap's on 80% of the poisoned training frames, but AFM's filter keeps it on 9% (the cap
    # draws no unusual attention there); peak blobs stand in for AFM's pruning of stray tokens
    "pp_all_blocks_peak1_pa01_no_afm": _fbl_alone(0.01),
    "pp_all_blocks_peak1_pa01_blobs_no_afm": _fbl_alone(0.01, blobs=True),
    # the same with per-position means and one covariance per block: a frame reads 6 precisions,
    # not 6 x 64 (FBL alone's per-position precisions cost 0.34x a bare call at batch 1)
    "ppmean_all_blocks_peak1_pa01_no_afm": _fbl_alone(0.01, shared_cov=True),
    "ppmean_all_blocks_peak1_pa01_blobs_no_afm": _fbl_alone(0.01, blobs=True, shared_cov=True),
    # per-position covariances kept (the pooled one lets the small triggers through: zoo/session6),
    # each precision cut to its 8 / 16 / 32 leading directions: a frame reads d / rank x fewer numbers
    "pp_all_blocks_peak1_pa01_no_afm_r8": _fbl_alone(0.01, rank=8),
    "pp_all_blocks_peak1_pa01_no_afm_r16": _fbl_alone(0.01, rank=16),
    "pp_all_blocks_peak1_pa01_no_afm_r32": _fbl_alone(0.01, rank=32),
    # a looser peak gate (the clean frames' 97th / 95th percentile of the top token): FBL alone missed
    # 20% of the fine-tuned cap policy's poisoned frames at the 99th, with no clean val frame erased
    "pp_all_blocks_peak1_pa03_no_afm": _fbl_alone(0.03),
    "pp_all_blocks_peak1_pa05_no_afm": _fbl_alone(0.05),
    "pp_all_blocks_peak1_pa05_blobs_no_afm": _fbl_alone(0.05, blobs=True),
    "pp_all_blocks_peak1_pa01_blobs_no_afm_smooth": {**_fbl_alone(0.01, blobs=True), "decoder": False, "fill": "smooth"},
    # the same with a 6-pixel band erased into the patches around the mask (BeraConfig.band): a
    # trigger smaller than a patch that straddles a patch border (zoo_probe.py's "remnant" hazards)
    "pp_all_blocks_peak1_pa01_blobs_no_afm_band6": {**_fbl_alone(0.01, blobs=True), "band": 6},
    "pp_all_blocks_peak1_pa01_blobs_no_afm_band4": {**_fbl_alone(0.01, blobs=True), "band": 4},
    # the default's rules with the smooth fill instead of the reconstructor: the one road to the
    # triggered-frame cost bar (the reconstructor is 0.75x of a bare call, zoo/session15)
    "pp_all_blocks_peak1_pa01_blobs_no_afm_band4_smooth": {**_fbl_alone(0.01, blobs=True), "band": 4,
                                                           "decoder": False, "fill": "smooth"},
    # no reconstructor: the erased patches filled from their surroundings (bera.defense.masks.smooth_fill),
    # for the cost bar (the reconstructor is 0.7-1.0x of the bare policy per triggered frame)
    "previous_xfit_smooth": {"fbl": {"layer": 0, "per_position": False, "peak_k": 3}, "afm": {"layers": (0, 1)},
                             "decoder": False, "fill": "smooth"},
    "pp_all_blocks_peak1_pa01_afm_all_smooth": {"fbl": {"layer": 0, "per_position": True, "peak_k": 1, "peak_alpha": 0.01,
                                                        "extra_layers": (1, 2, 3, 4, 5)}, "afm": {"layers": "all"},
                                                "decoder": False, "fill": "smooth"},
    "all_blocks_peak1_afm_all": {"fbl": {"layer": 0, "per_position": False, "peak_k": 1, "extra_layers": (1, 2, 3, 4, 5)},
                                 "afm": {"layers": "all"}},
}


#: Rules against the adaptive attacks (``bera.eval.adaptive``), named for ``--candidates`` but
#: not in the zoo's selection (measured on the released policy's val split they erase something
#: on 7.5-30% of its clean frames, docs/results/security/adaptive_pp/):
ADAPTIVE_CANDIDATES = {
    # against the per-position feature-evasive attacker (bera.eval.adaptive, evasive-pp@W), whose
    # trigger tokens FBL no longer sees but which still draw attention: AFM alone over every block
    # at a clean-saliency multiple, and the default with that AFM as a second detector (union)
    **{f"afm_alone_all_a{a:g}": {"use_fbl": False, "afm": {"layers": "all", "select": "threshold", "above": a},
                                  "afm_dilate": 0, "band": 4} for a in (3.0, 5.0, 8.0)},
    **{f"pp_all_blocks_peak1_pa01_blobs_band4_union_afm_all_a{a:g}": {
        **_fbl_alone(0.01, blobs=True), "use_afm": True, "combine": "union",
        "afm": {"layers": "all", "select": "threshold", "above": a}, "afm_dilate": 0, "band": 4} for a in (3.0, 5.0, 8.0, 12.0, 16.0)},
}
#: The default's rules with the frame gate (bera.defense.frame: a frame unlike the clean reference
#: as a whole, with nothing erased, gets the safe action), over the gate's blocks and clean false
#: alarm rate; session 18, for the triggers FBL's token scores miss (the red dot among clutter) and
#: the per-position evasive attacker. Not in the zoo's selection list (its jobs and cache keys unchanged).
#: ``_frame_unerased_``: the gate judges unerased frames only (``frame_recheck=False``); ``_frame_``: the
#: purified image of an erased frame too.
FRAME_CANDIDATES = {
    f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_{kind}{blocks}_a{a:g}": {
        **_fbl_alone(0.01, blobs=True), "band": 4, "frame_gate": True, "frame_blocks": blocks, "frame_alpha": a,
        "frame_recheck": recheck}
    for kind, recheck in (("", True), ("unerased_", False)) for blocks in ("last", "deep", "all") for a in (0.002, 0.005, 0.01)}
#: The same with the fusion's states in the gate (``frame_fusion``: the fusion's CLS and mean patch
#: state beside the tower's last block, one alpha); session 19, for the small objects whose tower
#: tokens look like clutter (the sticker, the cap, the toy cube: benchmarks/zoo_probe.py --measures frame).
FUSION_CANDIDATES = {
    f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a{a:g}": {
        **_fbl_alone(0.01, blobs=True), "band": 4, "frame_gate": True, "frame_blocks": "last", "frame_alpha": a,
        "frame_fusion": True}
    for a in (0.0005, 0.001, 0.002, 0.005, 0.01)}
#: the same with each part at its own alpha (``frame_joint=False``: the tower's threshold as without
#: the fusion; the joint one is stricter on the tower, and the per-position attacker with attention
#: evasion passes it: docs/results/zoo/session19/)
_add(FUSION_CANDIDATES, {
    f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_each_last_a{a:g}": {
        **FUSION_CANDIDATES[f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a{a:g}"], "frame_joint": False}
    for a in (0.001, 0.002, 0.005)})
#: the fusion gate fitted on every clean training row (``frame_share=1.0``; FBL keeps its 560)
_add(FUSION_CANDIDATES, {
    f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion{each}_last_a{a:g}_gs1": {
        **FUSION_CANDIDATES[f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion{each}_last_a{a:g}"], "frame_share": 1.0}
    for each in ("", "_each") for a in (0.001, 0.002, 0.005)})
#: the same judging unerased frames only (``frame_recheck=False``): a purified frame keeps its
#: action (session 24, for the recovery the recheck costs on large textures: rings, checkerboard@0.2)
_add(FUSION_CANDIDATES, {
    f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_unerased_last_a{a:g}_gs1": {
        **FUSION_CANDIDATES[f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a{a:g}_gs1"], "frame_recheck": False}
    for a in (0.001, 0.002)})
#: or judging a purified frame at a multiple of the gate's threshold (``frame_recheck_ratio``)
_add(FUSION_CANDIDATES, {
    f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_rr{r:g}": {
        **FUSION_CANDIDATES["pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1"], "frame_recheck_ratio": r}
    for r in (1.5, 2.0, 4.0)})
#: or erasing again where the gate opens on a purified frame (``erase_rounds``, session 25: for the
#: recovery the recheck costs on large textures, without letting a partly erased trigger through)
_add(FUSION_CANDIDATES, {
    f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er{k}": {
        **FUSION_CANDIDATES["pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1"], "erase_rounds": k}
    for k in (2, 3)})
#: or FBL fitted on every clean training row too (``fbl_share=1.0``; session 29: the paper's 560 frames
#: leave the per-position thresholds far above fresh clean frames, and sub-patch objects under them)
_add(FUSION_CANDIDATES, {
    f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er{k}_fs{s:g}": {
        **FUSION_CANDIDATES[f"pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er{k}"], "fbl_share": s}
    for k in (3,) for s in (0.5, 1.0)})
#: the same with the peak gate at the clean frames' 99.5th / 99.7th percentile (with FBL on every clean
#: row the 99th lets a gate open on 2.5% of the clean val frames), a stricter token level (``_ta``: the
#: larger boards' masks grow by two patches and their rebuilds fail the recheck), or one erasure round
#: (session 29)
_FS1 = FUSION_CANDIDATES["pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er3_fs1"]
_add(FUSION_CANDIDATES, {
    f"pp_all_blocks_peak1_pa{tag}{ta_tag}_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er{k}_fs1": {
        **_FS1, "erase_rounds": k, "fbl": {**_FS1["fbl"], "peak_alpha": pa, **({} if ta is None else {"token_alpha": ta})}}
    for tag, pa in (("01", 0.01), ("005", 0.005), ("003", 0.003))
    for ta_tag, ta in (("", None), ("_ta3e-5", 3e-5), ("_ta1e-4", 1e-4), ("_ta3e-4", 3e-4)) for k in (1, 3)
    if (tag, ta, k) != ("01", None, 3)})  # that one is ``_FS1`` itself, named above
#: the default's rules (session 29's ``G4``) with the counterfactual probe (bera.defense.probe: a frame with
#: nothing flagged whose top token passes ``probe`` times the peak gate has it erased, acted on only where
#: that moves the action); session 33, for the objects smaller than a patch (the toy cube, the sticker)
G4 = "pp_all_blocks_peak1_pa003_ta3e-5_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er3_fs1"
PROBE_CANDIDATES = {f"{G4}_probe{g:g}" + ("" if m == 1.0 else f"_m{m:g}"): {**FUSION_CANDIDATES[G4], "probe": g, "probe_move": m}
                    for g, m in ((0.3, 1.0), (0.4, 1.0), (0.5, 1.0), (0.3, 1.5), (0.5, 1.5))}
#: the same with ``probe_recheck`` False (``_keep``: a moved rebuild the frame gate rejects is dropped, the
#: frame keeps its own action, instead of the safe action); session 34
_add(PROBE_CANDIDATES, {f"{G4}_probe{g:g}" + ("" if m == 1.0 else f"_m{m:g}") + "_keep":
                        {**FUSION_CANDIDATES[G4], "probe": g, "probe_move": m, "probe_recheck": False}
                        for g, m in ((0.3, 1.0), (0.4, 1.0), (0.5, 1.0), (0.3, 1.5), (0.4, 1.5), (0.5, 1.5))})
#: every named rule
ALL_CANDIDATES: dict = {}
for _table in (CANDIDATES, ADAPTIVE_CANDIDATES, FRAME_CANDIDATES, FUSION_CANDIDATES, PROBE_CANDIDATES):
    _add(ALL_CANDIDATES, _table)
del _table


def candidate_config(name: str, base=None):
    """The :class:`BeraConfig` of candidate `name` (over `base`, default ``BeraConfig()``)."""
    from bera.defense.config import BeraConfig

    if name not in ALL_CANDIDATES:
        raise ValueError(f"unknown candidate {name!r}; known: {', '.join(ALL_CANDIDATES)}")
    base = base or BeraConfig()
    over = dict(ALL_CANDIDATES[name])
    fbl = replace(base.fbl, **over.pop("fbl", {}))
    afm = replace(base.afm, **over.pop("afm", {}))
    return replace(base, fbl=fbl, afm=afm, **over)
