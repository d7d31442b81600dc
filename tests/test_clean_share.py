"""benchmarks/clean_share.py: its candidate names."""

import pytest

from tests.bench_scripts import load

cs = load("clean_share")


def test_d_stands_for_the_default_rules_and_full_names_pass_through():
    full = "pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.002_gs1"
    assert cs.expand(f"D,D_frame_fusion_last_a0.002_gs1,{full}") == [cs.D, full, full]


@pytest.mark.parametrize("bad", ["D_no_such_rule", "Dx", "", ","])
def test_an_unknown_or_missing_candidate_is_named(bad):
    with pytest.raises(ValueError) as err:
        cs.expand(bad)
    assert repr(bad.replace("D", cs.D, 1) if bad.startswith("D_") else bad) in str(err.value) or "no candidates" in str(err.value)
