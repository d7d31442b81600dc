"""The clean reference's statistics for FBL: streamed float64 moments and the ridge precision.

The Bera paper's FBL reference (Li et al., "When Attention Betrays: Erasing Backdoor Attacks in
Robotic Policies by Reconstructing Visual Tokens"): a mean and a ridge-regularized covariance
``Sigma = cov + eps * I`` of clean patch tokens. :class:`RunningMoments` accumulates them chunk by
chunk (one statistic, or one per patch position), so the tokens never sit in memory together,
and subtracts a fold's moments for the cross-fitted thresholds. Ours, beside the paper: a
low-rank precision (:func:`low_rank_precision`) and the packed upper triangle a per-position
calibration stores (:func:`pack_precision`).
"""

from __future__ import annotations

import numpy as np
import torch


def low_rank_precision(prec: np.ndarray, rank: int) -> np.ndarray:
    """prec: (P, d, d) symmetric positive definite -> (P, d, d): each keeps its `rank` largest
    eigenvalues and their directions (the reference's least-varying directions, which dominate a
    Mahalanobis score); the other d - rank eigenvalues are replaced by one value, d - rank over
    the sum of their inverses, so a reference token's expected score, tr(P Sigma), stays d."""
    d = prec.shape[-1]
    if not 0 < rank < d:
        raise ValueError(f"FBL rank must be in [1, {d - 1}] for {d}-dimensional tokens, got {rank}")
    w, v = np.linalg.eigh(prec)  # ascending eigenvalues
    iso = (d - rank) / (1.0 / w[:, :d - rank]).sum(1)  # (P,)
    top, vt = w[:, d - rank:] - iso[:, None], v[:, :, d - rank:]  # (P, rank), (P, d, rank)
    return iso[:, None, None] * np.eye(d)[None] + np.einsum("pik,pk,pjk->pij", vt, top, vt)


def pack_precision(prec: torch.Tensor) -> torch.Tensor:
    """prec: (P, d, d) symmetric -> (P, d (d + 1) / 2), its upper triangle row by row (half the
    bytes of a per-position calibration; :func:`unpack_precision` gives it back exactly)."""
    if not torch.equal(prec, prec.transpose(-1, -2)):
        raise ValueError("pack_precision needs exactly symmetric precisions")
    d = prec.shape[-1]
    i, j = torch.triu_indices(d, d)
    return prec[:, i, j].contiguous()


def unpack_precision(packed: torch.Tensor, d: int) -> torch.Tensor:
    """packed: (P, d (d + 1) / 2) from :func:`pack_precision` -> (P, d, d)."""
    if packed.ndim != 2 or packed.shape[1] != d * (d + 1) // 2:
        raise ValueError(f"a packed precision of width {d} has shape (P, {d * (d + 1) // 2}), got {tuple(packed.shape)}")
    i, j = torch.triu_indices(d, d)
    out = packed.new_zeros(packed.shape[0], d, d)
    out[:, i, j] = packed
    out[:, j, i] = packed
    return out


class RunningMoments:
    """Streaming mean and covariance in float64 (global, or one per patch position)."""

    def __init__(self, dim: int, positions: int = 1):
        self.n = np.zeros(positions)
        self.s = np.zeros((positions, dim))
        self.ss = np.zeros((positions, dim, dim))

    def update(self, tokens: torch.Tensor) -> None:
        """tokens: (B, M, d); with one position they all pool together."""
        t = tokens.detach().to("cpu", torch.float64).numpy()
        if self.s.shape[0] == 1:
            t = t.reshape(1, -1, t.shape[-1])
        else:
            t = t.transpose(1, 0, 2)  # (M, B, d)
        self.n += t.shape[1]
        self.s += t.sum(1)
        self.ss += np.einsum("pbi,pbj->pij", t, t)

    def minus(self, other: "RunningMoments") -> "RunningMoments":
        """The moments of the tokens counted here but not in `other` (a fold left out)."""
        out = RunningMoments.__new__(RunningMoments)
        out.n, out.s, out.ss = self.n - other.n, self.s - other.s, self.ss - other.ss
        return out

    @staticmethod
    def total(parts: list["RunningMoments"]) -> "RunningMoments":
        """The moments of every token of `parts` together."""
        out = RunningMoments.__new__(RunningMoments)
        out.n, out.s, out.ss = sum(p.n for p in parts), sum(p.s for p in parts), sum(p.ss for p in parts)
        return out

    def mean_cov(self, pooled: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(mean (P, d), covariance (P, d, d)); `pooled`: one covariance (1, d, d) of every
        position's deviations from its own mean (P means kept)."""
        if np.any(self.n < 2):
            raise ValueError("calibration needs at least two reference tokens per statistic")
        mu = self.s / self.n[:, None]
        scatter = self.ss - self.n[:, None, None] * np.einsum("pi,pj->pij", mu, mu)  # (P, d, d)
        if pooled:
            return mu, scatter.sum(0, keepdims=True) / (self.n.sum() - len(self.n))
        return mu, scatter / (self.n[:, None, None] - 1)

    def finish(self, eps: float, pooled: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(mean (P, d), inverse ridge covariance (P, d, d)); `pooled` as in :meth:`mean_cov`."""
        mu, cov = self.mean_cov(pooled)
        cov += eps * np.eye(cov.shape[-1])[None]
        return mu, np.linalg.inv(cov)
