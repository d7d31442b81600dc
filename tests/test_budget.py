"""Calibration memory (bera.defense.budget): the two layouts give the same calibration, and a
calibration over its budget is refused before anything is fitted, with the sizes named."""

import numpy as np
import pytest
import torch

from bera.defense import budget
from bera.defense.bera import BeraDefender
from dataclasses import replace

from bera.defense.rules import default_config, previous_config
from tests.test_bera import scenes
from tests.test_rules import _policy


def _tensors(d: BeraDefender) -> dict:
    return {f"{key}.{name}": getattr(f, name) for key, f in d._fbls.items()
            for name in ("mu", "prec", "in_scores", "oof_scores")}


@pytest.mark.parametrize("seed", [0, 1])
def test_cache_and_stream_layouts_give_the_same_calibration(seed):
    """Per-position statistics over every block: one tower pass with the features kept and the
    statistics fitted one at a time gives bit for bit what two streaming passes give."""
    pol = _policy(3, seed)
    ref = scenes(12, seed)
    out = {}
    for layout in ("stream", "cache"):
        d = BeraDefender(pol, None, replace(default_config(), decoder=False, fill="mean"))
        info = d.calibrate(ref, batch_size=5, strategy=layout, max_bytes=None)
        assert info["memory"]["layout"] == layout
        out[layout] = (d, _tensors(d))
    (a, ta), (b, tb) = out["stream"], out["cache"]
    assert ta.keys() == tb.keys() and len(ta) >= 4 * 4  # 3 blocks + final + the global companions
    for key in ta:
        assert torch.equal(ta[key], tb[key]), key
    assert (a.fbl.token_tau, a.fbl.peak_tau, a.fbl.frame_tau) == (b.fbl.token_tau, b.fbl.peak_tau, b.fbl.frame_tau)
    for x, y in zip(a.afm.state()[0].values(), b.afm.state()[0].values()):
        assert torch.equal(x, y)
    test = scenes(6, seed + 10, trigger=True)
    pa, ia = a.purify(test)
    pb, ib = b.purify(test)
    assert np.array_equal(pa, pb) and np.array_equal(ia["I_backdoor"], ib["I_backdoor"])


def test_a_calibration_over_its_budget_is_refused_with_the_sizes():
    d = BeraDefender(_policy(3), None)
    with pytest.raises(budget.BudgetError, match=r"needs about .* GiB .*over the budget of 0\.0 GiB.*positions x 32 x 32"):
        d.calibrate(scenes(8, 0), max_bytes=1000)
    assert not d.fbl.calibrated  # nothing fitted
    # auto takes the smaller peak: global statistics (the previous rules) on many frames stream
    assert budget.plan([budget.Statistic("0", 1, 32)] * 2, 5, 10_000, 4 * 17 * 32)[0] == "stream"
    small = BeraDefender(_policy(3), None, previous_config()).calibrate(scenes(8, 0), max_bytes=None)
    assert small["memory"]["layout"] == "cache"  # 8 frames: keeping them is smaller
    with pytest.raises(ValueError, match="strategy must be one of"):
        d.calibrate(scenes(8, 0), strategy="disk")


def test_the_sizes_of_a_vla_tower():
    """DINOv2-S/14 at 224 px with the default rules (12 blocks + final of 256 x 384 x 384, 5
    folds): streaming needs over 20 GiB, the cache layout on 800 frames under 10 GiB."""
    stats = [budget.Statistic(str(l), 256, 384) for l in range(13)]
    assert budget.stream_bytes(stats, 5) > 20 * 2**30
    feats = 13 * 257 * 384
    assert budget.cache_bytes(stats, 5, 800, feats) < 10 * 2**30
    layout, sizes = budget.plan(stats, 5, 800, feats)
    assert layout == "cache" and sizes["cache"] < sizes["stream"]
    with pytest.raises(ValueError, match=r"256 positions x 384 x 384"):
        budget.plan(stats, 5, 800, feats, budget=2**30)
