"""FBL over several blocks: each block's scores normalized by its clean-token quantile, the token
score the largest of them; calibrated, saved and loaded like one block."""

import numpy as np
import pytest
import torch

from bera.defense.bera import BeraConfig, BeraDefender
from bera.defense.erase import MAEConfig, Reconstructor
from bera.defense.fbl import FBLConfig
from tests.test_bera import PATCH, SIZE, scenes, small_policy


@pytest.fixture(scope="module")
def pair():
    pol = small_policy()
    mae = Reconstructor(MAEConfig(image_size=SIZE, patch_size=PATCH, dim=32, enc_depth=1, dec_depth=1, heads=2,
                                  global_dim=32)).eval()
    one = BeraDefender(pol, mae, BeraConfig(fbl=FBLConfig(layer=0)))
    two = BeraDefender(pol, mae, BeraConfig(fbl=FBLConfig(layer=0, extra_layers=(1,))))
    ref = scenes(80, 0)
    one.calibrate(ref)
    two.calibrate(ref)
    return pol, mae, one, two


def test_combined_score_is_the_largest_normalized_block_score(pair):
    pol, _, one, two = pair
    assert two.feature_layers == (0, 1, "final") and one.feature_layers == (0, "final")
    imgs = scenes(5, 3, trigger=True)
    with torch.no_grad():
        r = two.tap.run(pol.preprocess(imgs), two.feature_layers, ())
    combined = two.fbl.score_features(r.features)
    own = two.fbl.score(r.features[0]) / two.fbl.scale
    part = two.fbl.parts[1].score(r.features[1]) / two.fbl.parts[1].token_tau
    assert torch.allclose(combined, torch.maximum(own, part), rtol=1e-5)
    assert (combined >= own - 1e-6).all() and (combined >= part - 1e-6).all()
    # the single-block scores are untouched by the option
    assert torch.allclose(one.fbl.score_features(r.features), one.fbl.score(r.features[0]))
    # thresholds are refitted on the combined reference scores: about token_alpha of them exceed
    ref = two.fbl.ref_scores
    assert float((ref > two.fbl.token_tau).float().mean()) <= 2 * two.config.fbl.token_alpha + 1e-3


def test_multi_block_calibration_round_trips(pair, tmp_path):
    pol, mae, _, two = pair
    two.save(str(tmp_path))
    back = BeraDefender.load(str(tmp_path), pol, mae)
    imgs = scenes(4, 5, trigger=True)
    a, ia = two.purify(imgs)
    b, ib = back.purify(imgs)
    assert np.allclose(ia["scores"], ib["scores"], rtol=1e-5) and np.array_equal(ia["I_backdoor"], ib["I_backdoor"])
    assert back.fbl.token_tau == pytest.approx(two.fbl.token_tau)


def test_bad_extra_layers():
    with pytest.raises(ValueError, match="repeat a block"):
        FBLConfig(layer=0, extra_layers=(0,))
    with pytest.raises(ValueError, match="tuple of block numbers"):
        FBLConfig(extra_layers=("deep",))
    with pytest.raises(ValueError, match="not blocks"):
        BeraDefender(small_policy(), None, BeraConfig(fbl=FBLConfig(extra_layers=(9,))))


def test_extra_layers_all_means_every_other_block(tmp_path):
    pol = small_policy()
    d = BeraDefender(pol, None, BeraConfig(fbl=FBLConfig(layer=0, extra_layers="all")))
    assert d.config.fbl.extra_layers == tuple(range(1, d.tap.num_layers)) and d.fbl_layers[0] == 0
    d.calibrate(scenes(12, 1))
    d.save(str(tmp_path))
    back = BeraDefender.load(str(tmp_path), pol, None, BeraConfig(fbl=FBLConfig(layer=0, extra_layers="all")))
    assert sorted(back.fbl.parts) == list(range(1, d.tap.num_layers))
    with pytest.raises(ValueError, match="tuple of block numbers"):
        FBLConfig(extra_layers="every")
