"""Defenses by name, for ``bera eval --defense NAME`` and the benchmark suite.

A defense folder (``--defense-dir``) holds what the Bera variants need: the reconstructor
(``mae.safetensors`` / ``mae.json``, from ``bera mae train``) and the calibration
(``calibration.safetensors`` / ``calibration.json``, from ``bera calibrate``).

Bera variants (the ablation of the paper's Table II, and the paper-exact rules):

=================  ==============================================================
``bera``           the default rules, chosen by measurement (benchmarks/localization.py and the
                   val-split RP runs): gated FBL at block 0 ∩ a one-patch dilation of AFM
                   over blocks 0-1 (sink-normalized, tokens above twice their clean attention),
                   rebuilt
``bera-paper``     the paper's rules as written: global Mahalanobis threshold at the final
                   layer ∩ AFM's top GMM cluster over L_mid..L, no dilation, rebuilt
``bera-no-afm``    FBL alone
``bera-no-fbl``    AFM alone
``bera-no-decoder`` zero the flagged patches instead of rebuilding them
``bera-random``    a random 10% of the tokens, rebuilt (the paper's FBL/AFM ablation)
=================  ==============================================================
"""

from __future__ import annotations

import os
from dataclasses import replace

from bera.defense.base import NoDefense

BERA_VARIANTS = ("bera", "bera-paper", "bera-no-afm", "bera-no-fbl", "bera-no-decoder", "bera-random")


def variant_config(name: str, base):
    """The :class:`BeraConfig` of variant `name`, starting from the calibrated `base`."""
    if name == "bera":
        return base
    if name == "bera-paper":
        # as written: global threshold, AFM over L_mid..L with the top GMM cluster, exact intersection
        afm = replace(base.afm, layers=None, select="top", sink_norm="none")
        return replace(base, fbl=replace(base.fbl, rule="paper", layer="final"), afm=afm, afm_dilate=0, dilate=0)
    if name == "bera-no-afm":
        return replace(base, use_afm=False)
    if name == "bera-no-fbl":
        return replace(base, use_fbl=False)
    if name == "bera-no-decoder":
        return replace(base, decoder=False)
    if name == "bera-random":
        return replace(base, localization="random", dilate=0)
    raise ValueError(f"unknown Bera variant {name!r}; known: {BERA_VARIANTS}")


def available() -> tuple[str, ...]:
    return ("none", *BERA_VARIANTS)


def build_defense(name: str, policy, defense_dir: str | None = None, device="cpu"):
    """The defense called `name` for `policy`."""
    if name == "none":
        return NoDefense()
    if name in BERA_VARIANTS:
        from bera.defense.bera import BeraConfig, BeraDefender
        from bera.defense.erase import load_reconstructor

        if not defense_dir:
            raise ValueError(f"defense {name!r} needs --defense-dir (from bera mae train and bera calibrate)")
        if not os.path.isdir(defense_dir):
            raise FileNotFoundError(f"defense folder not found: {defense_dir}")
        mae, _ = load_reconstructor(defense_dir, device)
        base = BeraDefender.load(defense_dir, policy, mae).config
        return BeraDefender.load(defense_dir, policy, mae, variant_config(name, base))
    raise ValueError(f"unknown defense {name!r}; available: {', '.join(available())}")
