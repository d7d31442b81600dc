"""benchmarks/score_cost.py's spectrum of the per-position precisions."""


import numpy as np
import torch

from tests.bench_scripts import load



def _mod():
    return load("score_cost")


class _Part:
    def __init__(self, cov: np.ndarray, eps: float, layer=0):
        self.config = type("C", (), {"eps": eps, "layer": layer})()
        self.prec = torch.from_numpy(np.linalg.inv(cov + eps * np.eye(cov.shape[-1]))).float()
        self.parts = {}


def test_spectrum_counts_the_directions_at_the_ridge():
    eps, d = 1e-3, 8
    # positions 0 and 2: 6 directions far below eps (at the ridge), 2 large; position 1: every direction large
    v0 = np.diag([1e-7] * 6 + [5.0, 2.0])
    v1 = np.diag(np.linspace(1.0, 3.0, d))
    rot = np.linalg.qr(np.random.default_rng(0).normal(size=(d, d)))[0]  # not axis-aligned
    cov = np.stack([rot @ v0 @ rot.T, rot @ v1 @ rot.T, rot @ v0 @ rot.T])
    fbl = _Part(cov, eps)
    fbl.parts = {1: _Part(cov[[1, 0, 2]].copy(), eps, layer=1)}
    out = _mod().spectrum(fbl)
    assert [s["block"] for s in out] == [0, 1]
    for s in out:
        assert s["positions"] == 3 and s["dim"] == d
        assert s["median_directions_under_1pct_eps"] == 6.0  # the median of 6, 0 and 6
        assert s["median_directions_under_5pct_eps"] == 6.0
        assert s["positions_with_none_under_5pct"] == 1
