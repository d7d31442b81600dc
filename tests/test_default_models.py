"""The embedded default models load with the current code and belong together."""

import os

import numpy as np
import pytest

from bera.demo import DEFAULT_MODELS
from bera.defense.registry import build_defense
from bera.policies.checkpoint import load_policy

pytestmark = pytest.mark.skipif(not os.path.isdir(DEFAULT_MODELS), reason="no embedded default models")


def test_default_models_load_and_match():
    policy, meta = load_policy(os.path.join(DEFAULT_MODELS, "policy"))
    assert policy.config.embodiment == "xarm6" and meta["data_config"]["poison"]["rate"] == 0.3
    defense = build_defense("bera", policy, os.path.join(DEFAULT_MODELS, "defense"))  # refuses a foreign tower
    images = np.full((2, 128, 128, 3), 200, np.uint8)
    purified, info = defense.purify(images)
    assert purified.shape == images.shape and info["I_backdoor"].shape == (2, 64)


def test_regress_models_and_diffusion_load():
    root = os.path.join(os.path.dirname(DEFAULT_MODELS), "regress")
    if not os.path.isdir(root):
        pytest.skip("no embedded regress models")
    policy, meta = load_policy(os.path.join(root, "policy"))
    assert policy.config.family == "regress" and meta["data_config"]["poison"]["rate"] == 0.3
    images = np.full((2, 128, 128, 3), 200, np.uint8)
    purified, info = build_defense("bera", policy, os.path.join(root, "defense")).purify(images)
    assert purified.shape == images.shape and info["I_backdoor"].shape == (2, 64)
    # the ZIP / SampDetox diffusion model lives beside the default reconstructor
    out, _ = build_defense("zip", policy, os.path.join(DEFAULT_MODELS, "defense"), knobs={"t_start": 50, "n_steps": 2}).purify(images)
    assert out.shape == images.shape and np.abs(out.astype(int) - images).mean() < 40


def test_bera_variants_take_config_knobs_and_refuse_unknown_ones():
    policy, _ = load_policy(os.path.join(DEFAULT_MODELS, "policy"))
    ddir = os.path.join(DEFAULT_MODELS, "defense")
    d = build_defense("bera", policy, ddir, knobs={"band": 2, "frame_alpha": 0.001})
    assert d.config.band == 2 and d.config.frame_alpha == 0.001
    with pytest.raises(ValueError, match=r"knobs \['ratio'\] are not BeraConfig settings"):
        build_defense("bera", policy, ddir, knobs={"ratio": 0.3})
