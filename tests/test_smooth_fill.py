"""The reconstructor-free erase: push-pull fill of the erased pixels from the kept ones."""

import numpy as np
import pytest

from bera.defense.bera import BeraConfig
from bera.defense.masks import fill_pixels, smooth_fill


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kept_pixels_unchanged_and_erased_follow_the_surroundings(seed):
    rng = np.random.default_rng(seed)
    n, h = 3, 64
    # a left-to-right ramp with a little noise: the fill of a hole must continue it
    ramp = np.linspace(40, 220, h)[None, None, :, None] * np.ones((n, h, h, 3))
    images = np.clip(ramp + rng.normal(0, 2, ramp.shape), 0, 255).round().astype(np.uint8)
    pix = np.zeros((n, h, h), bool)
    r, c = rng.integers(8, 40, 2)
    pix[:, r:r + 16, c:c + 16] = True
    out = smooth_fill(images, pix)
    assert out.dtype == np.uint8 and out.shape == images.shape
    assert np.array_equal(out[~pix], images[~pix])
    err = np.abs(out[pix].astype(float) - ramp[pix]).mean()
    assert err < 12.0, err  # black (zero fill) would be off by ~130 on average
    assert err < 0.2 * np.abs(fill_pixels(images, pix, "zero")[pix].astype(float) - ramp[pix]).mean()


def test_edge_cases():
    img = np.full((1, 32, 32, 3), 77, np.uint8)
    assert np.array_equal(smooth_fill(img, np.zeros((1, 32, 32), bool)), img)
    whole = smooth_fill(img, np.ones((1, 32, 32), bool))  # nothing kept: defined, finite output
    assert whole.dtype == np.uint8
    with pytest.raises(ValueError, match="divisible"):
        smooth_fill(np.zeros((1, 30, 30, 3), np.uint8), np.ones((1, 30, 30), bool))
    assert BeraConfig(decoder=False, fill="smooth").fill == "smooth"
    with pytest.raises(ValueError, match="fill"):
        BeraConfig(fill="blur")


def test_a_decoder_free_folder_loads_without_a_reconstructor(tmp_path):
    """A calibration made with decoder=False (e.g. fill="smooth") is a complete Bera folder; one whose
    rule needs the reconstructor but lacks it is refused with the command that makes it."""
    import shutil

    from bera.defense.bera import BeraConfig, BeraDefender
    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy

    policy, _ = load_policy("models/default/policy")
    frames = np.random.default_rng(0).integers(0, 255, (16, 128, 128, 3), dtype=np.uint8)
    d = BeraDefender(policy, None, BeraConfig(decoder=False, fill="smooth"))
    d.calibrate(frames)
    d.save(str(tmp_path / "smooth"))
    loaded = build_defense("bera", policy, str(tmp_path / "smooth"))
    assert loaded.config.fill == "smooth" and not loaded.config.decoder
    purified, info = loaded.purify(frames[:2])
    assert purified.shape == frames[:2].shape
    (tmp_path / "nomae").mkdir()
    for f in ("calibration.json", "calibration.safetensors"):
        shutil.copy(f"models/default/defense/{f}", tmp_path / "nomae")
    with pytest.raises(FileNotFoundError, match="bera mae train"):
        build_defense("bera", policy, str(tmp_path / "nomae"))
