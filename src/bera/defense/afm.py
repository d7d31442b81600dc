"""Attention-Driven Filtering Mechanism (AFM), the Bera paper's Section "Attention-Driven
Filtering Mechanism" (Li et al., "When Attention Betrays", deep-layer attention grabbing).

For each layer l in L_mid..L: the head-mean attention ``A_bar = mean_h A^(l,h)`` (T x T), the
token saliency ``v_j = T^-1 sum_i A_bar[i, j]`` over the image-token columns, a 1-D Gaussian
mixture with K = 6 components fitted to the M saliencies of each image, and the component with
the highest mean saliency as that layer's candidates. I_filter is the union over layers;
Bera intersects it with FBL's anomalies.

The mixture is a batched, vectorized EM in torch (all images and layers at once) and
deterministic: three fixed starts run side by side and the
best likelihood wins (see ``fit_gmm_1d``), so no random initialization is involved. Degenerate inputs (constant saliency, fewer distinct
values than K) are handled by a variance floor, without warnings.

Attention sinks - tokens that draw attention on clean frames too - would win the top cluster on
every frame; with ``sink_norm="ratio"`` (default) each position's saliency is divided by its mean
on clean calibration frames, so only attention that is unusual for that position counts.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

SINK_NORMS = ("none", "ratio")
SELECTS = ("top", "above_clean")


@dataclass(frozen=True)
class AFMConfig:
    """AFM settings.

    Args:
        layers: blocks to read; None = L_mid..L with L_mid = depth // 2 (the paper's choice);
            "all" = every block.
        k: mixture components (paper: 6, matched to the arm's degrees of freedom).
        iters: EM iterations.
        var_floor: variance floor (relative to the values' overall variance).
        sink_norm: "ratio" (divide by the clean mean saliency per position) or "none".
        select: which mixture components are candidates: "top" (the paper: the one with the
            highest mean) or "above_clean" (every component whose mean exceeds the clean level,
            ``above`` times the clean mean saliency; needs ``sink_norm="ratio"``).
        above: clean-level multiple for ``select="above_clean"``.
    """

    layers: tuple[int, ...] | str | None = "all"
    k: int = 6
    iters: int = 60
    var_floor: float = 1e-4
    sink_norm: str = "ratio"
    select: str = "above_clean"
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
        if self.select == "above_clean" and self.sink_norm != "ratio":
            raise ValueError("AFM select='above_clean' needs sink_norm='ratio'")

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
    a = attn.mean(dim=1)  # (B, T, T)
    return a[:, :, num_prefix:].mean(dim=1)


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


def _log_gauss(x, means, variances):
    return -0.5 * (torch.log(2 * torch.pi * variances)[:, None, :] + (x[:, :, None] - means[:, None, :]) ** 2 / variances[:, None, :])


def _em(x, means, variances, weights, floor, iters, tol):
    b, n = x.shape
    prev = torch.full((b,), -torch.inf, dtype=x.dtype)
    for _ in range(iters):
        logp = _log_gauss(x, means, variances) + torch.log(weights)[:, None, :]
        norm = torch.logsumexp(logp, dim=-1, keepdim=True)
        resp = (logp - norm).exp()
        ll = norm.squeeze(-1).mean(1)
        nk = resp.sum(1) + 1e-12
        weights = nk / n
        means = (resp * x[:, :, None]).sum(1) / nk
        variances = (resp * (x[:, :, None] - means[:, None, :]) ** 2).sum(1) / nk + floor
        if torch.all((ll - prev).abs() < tol):
            break
        prev = ll
    logp = _log_gauss(x, means, variances) + torch.log(weights)[:, None, :]
    norm = torch.logsumexp(logp, dim=-1, keepdim=True)
    return means, variances, weights, (logp - norm).exp(), norm.squeeze(-1).mean(1)


def _farthest_first(x, k: int):
    """Deterministic seeds (B, K): the median, then repeatedly the value farthest from all seeds."""
    seeds = [x.median(dim=1).values]
    for _ in range(k - 1):
        d = torch.stack([(x - s[:, None]).abs() for s in seeds], dim=-1).min(-1).values
        seeds.append(x.gather(1, d.argmax(1, keepdim=True)).squeeze(1))
    return torch.stack(seeds, dim=1)


def _kmeans_1d(x, means, floor, iters: int = 30):
    """Lloyd's k-means from `means`: (B, N) values -> centres (B, K), within-cluster variances."""
    for _ in range(iters):
        lab = (x[:, :, None] - means[:, None, :]).abs().argmin(-1)
        one = torch.nn.functional.one_hot(lab, means.shape[1]).to(x.dtype)
        cnt = one.sum(1)
        means = torch.where(cnt > 0, (one * x[:, :, None]).sum(1) / cnt.clamp_min(1), means)
    lab = (x[:, :, None] - means[:, None, :]).abs().argmin(-1)
    one = torch.nn.functional.one_hot(lab, means.shape[1]).to(x.dtype)
    var = (one * (x[:, :, None] - means[:, None, :]) ** 2).sum(1) / one.sum(1).clamp_min(1)
    return means, var + floor


def fit_gmm_1d(values: torch.Tensor, k: int = 6, iters: int = 60, var_floor: float = 1e-4, tol: float = 1e-7) -> GMMResult:
    """Fit a K-component 1-D Gaussian mixture to each row of `values`.

    Three deterministic starts run side by side and the best log-likelihood wins per row:
    components at the means of K equal-count groups of the sorted values, at the centres of K
    equal-width bins of the value range (suits long tails, e.g. one salient token), and at the
    k-means centres reached from farthest-first seeds.

    Args:
        values: (B, N) float; each row is one independent fit.
        k: components (clamped to N).
        var_floor: variance floor as a fraction of each row's variance (plus a tiny absolute
            floor): keeps constant or repeated values finite and stops single-point components.

    Returns:
        :class:`GMMResult`.
    """
    x = values.double()
    b, n = x.shape
    k = min(k, n)
    order = x.sort(dim=1).values
    floor = (x.var(dim=1, unbiased=False) * var_floor + 1e-12)[:, None]
    groups = torch.tensor_split(torch.arange(n), k)
    m1 = torch.stack([order[:, g].mean(1) for g in groups], dim=1)
    v1 = torch.stack([order[:, g].var(1, unbiased=False) for g in groups], dim=1) + floor
    lo, hi = order[:, :1], order[:, -1:]
    m2 = lo + (hi - lo) * (torch.arange(k, dtype=x.dtype) + 0.5) / k
    v2 = ((hi - lo) / k) ** 2 / 4 + floor
    v2 = v2.expand(-1, k)
    m3, v3 = _kmeans_1d(x, _farthest_first(x, k), floor)
    w = torch.full((3 * b, k), 1.0 / k, dtype=x.dtype)
    means, variances, weights, resp, ll = _em(
        torch.cat([x, x, x]), torch.cat([m1, m2, m3]), torch.cat([v1, v2, v3]), w, torch.cat([floor] * 3), iters, tol
    )
    pick = ll.view(3, b).argmax(0)  # the start with the best likelihood, per row
    rows = torch.arange(b) + pick * b
    return GMMResult(means[rows].float(), variances[rows].float(), weights[rows].float(), resp[rows].float(),
                     ll[rows].float())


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
            v = sal / self.clean_mean[list(self.layers)].to(sal.device)[:, None, :].clamp_min(1e-8)
        l, b, m = v.shape
        fit = fit_gmm_1d(v.reshape(l * b, m), self.config.k, self.config.iters, self.config.var_floor)
        if self.config.select == "top":
            keep = fit.top_cluster()
        else:
            keep = (fit.means > self.config.above).gather(1, fit.labels)
        return keep.reshape(l, b, m).any(dim=0)

    def state(self) -> tuple[dict, dict]:
        tensors = {} if self.clean_mean is None else {"afm.clean_mean": self.clean_mean}
        return tensors, {"config": {**asdict(self.config), "layers": list(self.layers)}}
