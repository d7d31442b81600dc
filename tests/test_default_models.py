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
