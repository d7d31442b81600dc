"""The named rule sets (bera.defense.rules): the default is the trigger zoo's val choice, and the
previous default, the paper's rules and the closed-loop variants keep their own rules whatever
the calibration's default."""

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from bera.defense.bera import BeraConfig, BeraDefender
from bera.defense.registry import variant_config
from bera.defense.rules import (NO_PROBE, RULES, default_config, gate_config, paper_config, previous_config, probe_config,
                               rules_config, tokens_config)
from bera.eval.candidates import candidate_config
from bera.policies.vla import PolicyConfig, VLAPolicy
from tests.test_bera import PATCH, SIZE, scenes, small_policy


def _policy(depth: int, seed: int = 0) -> VLAPolicy:
    torch.manual_seed(seed)
    cfg = PolicyConfig(joint_names=("a", "b"), tasks=("lift_cube",), image_size=SIZE, patch_size=PATCH, embed_dim=32,
                       depth=depth, num_heads=2, fusion_depth=1, vocab=("lift", "the", "cube"), bins=16,
                       action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    return VLAPolicy(cfg).eval()


def test_the_default_is_the_val_choice_and_the_previous_its_candidate():
    """The default equals the committed val selection's choice (session 34's over all 23 development
    policies, docs/results/zoo/session34/val_choice.json: session 29's ``G4`` with the counterfactual
    probe), and the gate rules session 29's (docs/results/zoo/session29/val_fourteen_s29.json:
    ..._pa003_ta3e-5_..._gs1_er3_fs1, written for a 6-block tower with a fusion) once "every block"
    is resolved on a 6-block tower, its fusion read where the policy has one ("auto"); on another
    depth it reads every block of that tower. The token rules alone are session 11's choice."""
    root = Path(__file__).resolve().parents[1]
    with open(root / "docs/results/zoo/session29/val_fourteen_s29.json") as f:
        g4 = json.load(f)["chosen"]
    assert g4 == "pp_all_blocks_peak1_pa003_ta3e-5_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er3_fs1"
    with open(root / "docs/results/zoo/session34/val_choice.json") as f:
        pick = json.load(f)["chosen"]
    assert pick.startswith(g4 + "_probe")
    six = _policy(6)
    resolved = lambda name: replace(BeraDefender(six, None, candidate_config(name)).config, frame_fusion="auto")
    chosen = resolved(pick)
    assert BeraDefender(six, None).config == chosen  # no config given: the default
    assert BeraDefender(six, None, default_config()).config == chosen
    assert BeraDefender(six, None, gate_config()).config == resolved(g4)
    assert BeraDefender(six, None, tokens_config()).config == BeraDefender(
        six, None, candidate_config("pp_all_blocks_peak1_pa01_blobs_no_afm_band4")).config
    assert BeraDefender(_policy(3), None).config.fbl.extra_layers == (1, 2)
    assert previous_config() == candidate_config("previous")
    d = default_config()
    assert d.probe > 0 and replace(d, **NO_PROBE) == gate_config()
    g = gate_config()
    assert g.fbl.per_position and not g.use_afm and g.use_fbl and g.decoder and g.fbl.cross_fit > 0
    assert g.fbl.peak_components and g.band == 4 and g.probe == 0
    assert g.frame_gate and g.frame_fusion == "auto" and g.frame_alpha == 0.001 and g.frame_share == 1.0 and g.erase_rounds == 3
    assert g.fbl_share == 1.0 and g.fbl.peak_alpha == 0.003 and g.fbl.token_alpha == 3e-5
    tok = tokens_config()
    assert replace(g, frame_gate=False, frame_fusion=False, frame_alpha=BeraConfig().frame_alpha, frame_share=None,
                   erase_rounds=1, fbl_share=None, fbl=tok.fbl) == tok  # the token rules, refitted, plus the gate
    assert replace(g.fbl, peak_alpha=tok.fbl.peak_alpha, token_alpha=tok.fbl.token_alpha) == tok.fbl
    assert [rules_config(n) for n in RULES] == [default_config(), gate_config(), tokens_config(), previous_config(),
                                                paper_config(), probe_config()]
    p = probe_config()
    assert p.probe > 0 and p.probe_recheck and p == replace(g, probe=p.probe, probe_move=p.probe_move)
    assert previous_config(d).probe == paper_config(d).probe == 0  # (the rule sets that predate the probe)
    with pytest.raises(ValueError, match="unknown rule set 'magic'"):
        rules_config("magic")


def test_variants_keep_their_rules_over_the_new_default():
    """Over a default calibration, bera-previous, bera-paper and the closed-loop variants give the
    very configs they gave over the previous default's calibration (the closed-loop ones were
    chosen with it); the ablations read the default's own rules."""
    new, old = default_config(), previous_config()
    for name in ("bera-previous", "bera-paper", "bera-temporal", "bera-closed-loop"):
        assert variant_config(name, new) == variant_config(name, old), name
    assert variant_config("bera-paper", new).use_afm and variant_config("bera-previous", new).use_afm
    # the closed-loop rules over the dataclass defaults they were chosen on (BeraConfig() was the
    # previous default, cross-fitted), exactly as before the switch
    was = BeraConfig()
    assert variant_config("bera-temporal", new) == replace(was, temporal=True)
    cl = variant_config("bera-closed-loop", new)
    assert cl == replace(was, temporal=True, band=cl.band, fbl=replace(was.fbl, blob_rel=cl.fbl.blob_rel,
                                                                         frame_alpha=cl.fbl.frame_alpha,
                                                                         peak_margin=cl.fbl.peak_margin))
    assert cl.fbl.cross_fit == 5 and variant_config("bera-previous", new).fbl.cross_fit == 0
    assert variant_config("bera-no-afm", new) == new  # the default reads no AFM
    # the default without its frame gate: since session 29 its FBL is refitted (every clean row, its levels),
    # so it is the token rules at those levels, not session 11's
    tok = variant_config("bera-tokens", new)
    assert replace(tok, fbl_share=None, fbl=tokens_config().fbl) == tokens_config() and tok.fbl == new.fbl
    assert variant_config("bera-frame", new).frame_fusion is False and variant_config("bera-frame-fusion", new).frame_fusion is True
    no_fbl = variant_config("bera-no-fbl", new)
    assert no_fbl.use_afm and not no_fbl.use_fbl
    assert variant_config("bera-no-decoder", new) == replace(new, decoder=False)


def test_a_default_calibration_serves_the_previous_rules_exactly(tmp_path):
    """bera-previous loaded from a default calibration flags exactly what a calibration made with
    the previous rules on the same frames flags (the global companion is the same statistic)."""
    pol = small_policy(4)
    ref, probe = scenes(40, 11), np.concatenate([scenes(6, 12, trigger=True), scenes(6, 13)])
    d = BeraDefender(pol, None)
    d.calibrate(ref)
    d.save(str(tmp_path / "new"))
    p = BeraDefender(pol, None, previous_config())
    p.calibrate(ref)
    back = BeraDefender.load(str(tmp_path / "new"), pol, None, variant_config("bera-previous", d.config))
    _, a = back.purify(probe)
    _, b = p.purify(probe)
    assert a["I_anom"].any()  # FBL flags the probe's boards: the comparison is not of empty masks alone
    for k in ("scores", "I_anom", "I_filter", "I_backdoor"):
        assert np.array_equal(a[k], b[k]), k


def test_cli_calibrate_rules(tmp_path, capsys):
    """bera calibrate --rules picks the rule set (the default: per-position over every block), and
    its overrides are checked."""
    import json

    from bera import cli

    data = tmp_path / "d.h5"
    assert cli.main(["data", "generate", "--out", str(data), "--tasks", "lift_cube", "--episodes", "6", "--poison-rate", "0.3",
                     "--workers", "1", "--quiet"]) == 0
    ck = tmp_path / "policy"
    assert cli.main(["train", "--data", str(data), "--out", str(ck), "--epochs", "1", "--batch-size", "4",
                     "--embed-dim", "32", "--depth", "2", "--heads", "2", "--quiet"]) == 0
    base = ["calibrate", "--policy", str(ck), "--reference", str(data), "--share", "1.0"]
    for rules, per_pos, afm in (("default", True, False), ("previous", False, True), ("probe", True, False)):
        out = tmp_path / rules
        assert cli.main([*base, "--out", str(out), *([] if rules == "default" else ["--rules", rules])]) == 0
        doc = json.load(open(out / "calibration.json"))
        cfg = doc["config"]
        assert cfg["fbl"]["per_position"] is per_pos and cfg["use_afm"] is afm
        probed = rules != "previous"  # (the default and session 33's probe: its action spread kept)
        assert (cfg["probe"] > 0) is probed and ("probe" in doc) is probed
    assert cli.main([*base, "--out", str(tmp_path / "g"), "--no-per-position"]) == 0
    assert json.load(open(tmp_path / "g" / "calibration.json"))["config"]["fbl"]["per_position"] is False
    with pytest.raises(SystemExit, match="--layer must be a block number or 'final', got 'top'"):
        cli.main([*base, "--out", str(tmp_path / "x"), "--layer", "top"])
    with pytest.raises(SystemExit, match="ratio must be >= 1"):
        cli.main([*base, "--out", str(tmp_path / "x"), "--ratio", "0.5"])
    with pytest.raises(SystemExit):
        cli.main([*base, "--out", str(tmp_path / "x"), "--rules", "magic"])
    assert "invalid choice: 'magic'" in capsys.readouterr().err
    # the memory budget (bera.defense.budget): refused with the sizes named, nothing written
    with pytest.raises(SystemExit, match=r"needs about .* over the budget .*\(--max-memory-gb\)"):
        cli.main([*base, "--out", str(tmp_path / "m"), "--max-memory-gb", "1e-6"])
    assert not (tmp_path / "m" / "calibration.json").exists()
    with pytest.raises(SystemExit, match="--max-memory-gb must be > 0, got 0.0"):
        cli.main([*base, "--out", str(tmp_path / "m"), "--max-memory-gb", "0"])


def test_rules_key_names_a_rule_set_and_leaves_a_neutral_new_field_out():
    from dataclasses import replace

    from bera.defense.rules import KEY_NEUTRAL, default_config, gate_config, rules_key, tokens_config

    assert rules_key() == rules_key(default_config()) != rules_key(gate_config()) != rules_key(tokens_config())
    d = gate_config()  # (the default without the probe: sessions 29-33's, whose caches were keyed before the probe)
    one = replace(d, erase_rounds=1)  # session 23's default, whose caches were keyed before these fields
    bare = one.to_dict()
    for name, value in KEY_NEUTRAL.items():  # at its neutral value the field is as if absent
        assert bare.pop(name) == value
    assert rules_key(one) == hashlib.sha256(json.dumps(bare, sort_keys=True).encode()).hexdigest()[:16]
    assert rules_key(replace(d, frame_recheck_ratio=2.0)) != rules_key(d)
    assert rules_key(d) != rules_key(one)  # the second round is a rule of its own: caches keyed before it are not read as it
