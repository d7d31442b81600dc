"""Attention-Driven Filtering Mechanism (AFM), the Bera paper's Section "Attention-Driven
Filtering Mechanism" (Li et al., "When Attention Betrays", deep-layer attention grabbing).

For each layer l in L_mid..L: the head-mean attention ``A_bar = mean_h A^(l,h)`` (T x T), the
token saliency ``v_j = T^-1 sum_i A_bar[i, j]`` over the image-token columns, a 1-D Gaussian
mixture with K = 6 components fitted to the M saliencies of each image, and the component with
the highest mean saliency as that layer's candidates. I_filter is the union over layers;
Bera intersects it with FBL's anomalies.

The mixture is a batched, vectorized EM in numpy (all images and layers at once) and
deterministic: a fixed farthest-first start (see ``fit_gmm_1d``), no random initialization. Degenerate inputs (constant saliency, fewer distinct
values than K) are handled by a variance floor, without warnings.

Attention sinks - tokens that draw attention on clean frames too - would win the top cluster on
every frame; with ``sink_norm="ratio"`` (default) each position's saliency is divided by its mean
on clean calibration frames, so only attention that is unusual for that position counts.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

SINK_NORMS = ("none", "ratio")
SELECTS = ("top", "above_clean", "threshold")


@dataclass(frozen=True)
class AFMConfig:
    """AFM settings.

    Args:
        layers: blocks to read; None = L_mid..L with L_mid = depth // 2 (the paper's choice);
            "all" = every block. Default (0, 1): on the reference policy the trigger draws
            unusual attention in the first blocks, not the deep ones (chosen on the val split:
            RP 93.3 vs 89.2 for all blocks; L_mid..L loses the trigger, ASR ~88%).
        k: mixture components (paper: 6, matched to the arm's degrees of freedom).
        iters: EM iterations.
        var_floor: variance floor (relative to the values' overall variance).
        sink_norm: "ratio" (divide by the clean mean saliency per position) or "none".
        select: which tokens are candidates: "top" (the paper: the mixture component with the
            highest mean), "above_clean" (every component whose mean exceeds ``above`` times
            the clean mean saliency) or "threshold" (every token above ``above`` times its clean
            saliency, no mixture: the same test without the clustering, at a fraction of the
            cost). The last two need ``sink_norm="ratio"``.
        above: clean-level multiple for "above_clean" and "threshold".
    """

    layers: tuple[int, ...] | str | None = (0, 1)
    k: int = 6
    iters: int = 40
    var_floor: float = 1e-4
    sink_norm: str = "ratio"
    select: str = "threshold"
    above: float = 2.0

    def __post_init__(self) -> None:
        if self.k < 2:
            raise ValueError(f"AFM needs k >= 2 components, got {self.k}")
        if self.iters < 1:
            raise ValueError(f"AFM iters must be >= 1, got {self.iters}")
        if self.sink_norm not in SINK_NORMS:
            raise ValueError(f"AFM sink_norm must be one of {SINK_NORMS}, got {self.sink_norm!r}")
        if self.select not in SELECTS:
            raise ValueError(f"AFM select must be one of {SELECTS}, got {self.select!r}")
        if self.select != "top" and self.sink_norm != "ratio":
            raise ValueError(f"AFM select={self.select!r} needs sink_norm='ratio'")

    def resolve_layers(self, depth: int) -> tuple[int, ...]:
        if self.layers is None:
            return tuple(range(depth // 2, depth))
        if self.layers == "all":
            return tuple(range(depth))
        bad = [l for l in self.layers if not -depth <= l < depth]
        if bad:
            raise ValueError(f"AFM layers {bad} out of range for depth {depth}")
        return tuple(sorted({l % depth for l in self.layers}))


def saliency(attn: torch.Tensor, num_prefix: int) -> torch.Tensor:
    """attn: (B, H, T, T) -> v: (B, M), mean attention each image token receives (head-mean)."""
    return attn[..., num_prefix:].mean(dim=(1, 2))  # over heads and query rows at once


@dataclass
class GMMResult:
    """Batched 1-D mixture fit.

    Args:
        means, variances, weights: (B, K).
        resp: (B, N, K) responsibilities.
        log_likelihood: (B,) mean log-likelihood per value.
    """

    means: torch.Tensor
    variances: torch.Tensor
    weights: torch.Tensor
    resp: torch.Tensor
    log_likelihood: torch.Tensor

    @property
    def labels(self) -> torch.Tensor:
        """(B, N) most responsible component."""
        return self.resp.argmax(-1)

    def top_cluster(self) -> torch.Tensor:
        """(B, N) bool: values assigned to the component with the highest mean."""
        return self.labels == self.means.argmax(-1, keepdim=True)


def _em(x, means, variances, weights, floor, iters, tol: float = 1e-6):
    """Batched 1-D EM. x: (R, 1, N); means, variances, weights: (R, K, 1); floor: (R, 1, 1).
    Stops early once no row's mean log-likelihood moves by more than `tol`."""
    n = x.shape[-1]
    prev = None
    for it in range(iters + 1):
        d2 = (x - means) ** 2
        logp = np.log(weights) - 0.5 * np.log(2 * np.pi * variances) - d2 / (2 * variances)  # (R, K, N)
        top = logp.max(1, keepdims=True)
        p = np.exp(logp - top)
        s = p.sum(1, keepdims=True)
        norm = top + np.log(s)  # (R, 1, N) per-value log-likelihood
        resp = p / s
        ll = norm[:, 0].mean(-1)
        if it == iters or (prev is not None and np.max(np.abs(ll - prev)) < tol):
            break
        prev = ll
        nk = resp.sum(-1, keepdims=True) + 1e-12
        weights = nk / n
        means = (resp * x).sum(-1, keepdims=True) / nk
        variances = (resp * (x - means) ** 2).sum(-1, keepdims=True) / nk + floor
    return means[..., 0], variances[..., 0], weights[..., 0], resp, ll


def _farthest_first(x, k: int):
    """Deterministic seeds (R, K): the median, then repeatedly the value farthest from all seeds."""
    seeds = [np.median(x, axis=1)]
    dist = np.abs(x - seeds[0][:, None])
    rows = np.arange(len(x))
    for _ in range(k - 1):
        nxt = x[rows, dist.argmax(1)]
        seeds.append(nxt)
        dist = np.minimum(dist, np.abs(x - nxt[:, None]))
    return np.stack(seeds, axis=1)


def _kmeans_1d(x, means, floor, iters: int = 8):
    """Lloyd's k-means from `means`: (R, N) values -> centres (R, K), within-cluster variances."""
    k = means.shape[1]
    xk = x[:, None, :]
    for _ in range(iters + 1):
        one = np.abs(xk - means[:, :, None]).argmin(1)[:, None, :] == np.arange(k)[None, :, None]  # (R, K, N)
        cnt = one.sum(-1)
        var = (one * (xk - means[:, :, None]) ** 2).sum(-1) / np.maximum(cnt, 1)
        means = np.where(cnt > 0, (one * xk).sum(-1) / np.maximum(cnt, 1), means)
    return means, var + floor


def fit_gmm_1d(values, k: int = 6, iters: int = 40, var_floor: float = 1e-4) -> GMMResult:
    """Fit a K-component 1-D Gaussian mixture to each row of `values` (numpy EM, float64).

    Deterministic start: farthest-first seeds (the median, then repeatedly the value farthest
    from every seed, which reaches the tail where a trigger's saliency sits), refined by a few
    k-means steps; then EM until the likelihood stops moving.

    Args:
        values: (B, N) array or tensor; each row is one independent fit.
        k: components (clamped to N).
        iters: EM iterations at most.
        var_floor: variance floor as a fraction of each row's variance (plus a tiny absolute
            floor): keeps constant or repeated values finite and stops single-point components.

    Returns:
        :class:`GMMResult` (torch tensors).
    """
    x = values.detach().cpu().double().numpy() if isinstance(values, torch.Tensor) else np.asarray(values, np.float64)
    b, n = x.shape
    k = min(k, n)
    floor = (x.var(axis=1) * var_floor + 1e-12)[:, None]
    m0, v0 = _kmeans_1d(x, _farthest_first(x, k), floor)
    means, variances, weights, resp, ll = _em(
        x[:, None, :], m0[..., None], v0[..., None], np.full((b, k, 1), 1.0 / k), floor[..., None], iters
    )
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    return GMMResult(t(means), t(variances), t(weights), t(resp.transpose(0, 2, 1)), t(ll))


class AFM:
    """Attention filter over a tapped pass.

    Args:
        config: :class:`AFMConfig`.
        depth: number of blocks of the tower.
    """

    def __init__(self, config: AFMConfig | None = None, depth: int = 6):
        self.config = config or AFMConfig()
        self.depth = depth
        self.layers = self.config.resolve_layers(depth)
        self.clean_mean: torch.Tensor | None = None  # (depth, M) mean clean saliency, every block

    def saliencies(self, tap_result, layers=None) -> torch.Tensor:
        """(L, B, M) saliency of each layer in `layers` (default: the configured ones)."""
        layers = self.layers if layers is None else layers
        return torch.stack([saliency(tap_result.attention(l), tap_result.num_prefix) for l in layers])

    def fit(self, saliency_batches) -> None:
        """Clean mean saliency of every block and position, from (depth, B, M) batches."""
        total, count = None, 0
        for s in saliency_batches:
            if s.shape[0] != self.depth:
                raise ValueError(f"AFM calibration needs the saliency of all {self.depth} blocks, got {s.shape[0]}")
            total = s.sum(1) if total is None else total + s.sum(1)
            count += s.shape[1]
        if total is None:
            raise ValueError("AFM calibration got no frames")
        self.clean_mean = (total / count).float()

    def filter(self, sal: torch.Tensor) -> torch.Tensor:
        """sal: (L, B, M) -> I_filter as a mask (B, M): union over layers of the top GMM cluster."""
        v = sal
        if self.config.sink_norm == "ratio":
            if self.clean_mean is None:
                raise RuntimeError("AFM sink normalization needs calibration (fit)")
            v = sal / self._clean_level(sal.device)
        l, b, m = v.shape
        if self.config.select == "threshold":
            return (v > self.config.above).any(dim=0)
        fit = fit_gmm_1d(v.reshape(l * b, m), self.config.k, self.config.iters, self.config.var_floor)
        if self.config.select == "top":
            keep = fit.top_cluster()
        else:
            keep = (fit.means > self.config.above).gather(1, fit.labels)
        return keep.reshape(l, b, m).any(dim=0)

    def _clean_level(self, device) -> torch.Tensor:
        """(L, 1, M) the configured layers' clean mean saliency (floored), on `device`; kept
        between calls (the per-frame path), remade when ``clean_mean`` is replaced."""
        c = getattr(self, "_level", None)
        if c is None or c[0] is not self.clean_mean or c[1] != device:
            level = self.clean_mean[list(self.layers)].to(device)[:, None, :].clamp_min(1e-8)
            self._level = c = (self.clean_mean, device, level)
        return c[2]

    def state(self) -> tuple[dict, dict]:
        tensors = {} if self.clean_mean is None else {"afm.clean_mean": self.clean_mean}
        return tensors, {"config": {**asdict(self.config), "layers": list(self.layers)}}
