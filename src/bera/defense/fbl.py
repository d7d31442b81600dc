"""Feature-Guided Backdoor Localization (FBL), the Bera paper's Section "Feature-Guided
Backdoor Localization" (Li et al., "When Attention Betrays: Erasing Backdoor Attacks in Robotic
Policies by Reconstructing Visual Tokens").

A clean reference: the patch tokens of clean success episodes give a mean and a ridge-regularized
covariance, ``Sigma = cov + eps * I``, accumulated in float64 chunk by chunk so the N = M |S_ref|
tokens never sit in memory together. A test token's score is its squared Mahalanobis distance
``s_j = (b_j - mu)^T Sigma^-1 (b_j - mu)``.

Two rules turn scores into the anomalous set I_anom:

* ``"paper"``: I_anom = {j : s_j > tau_alpha}, with tau_alpha the chi-square (d, 1 - alpha)
  quantile or the empirical (1 - alpha) quantile of the reference scores, read at the final layer.
* ``"gated"``: a frame gate first - the image's median token score must exceed the clean
  frames' (1 - frame_alpha) quantile of that median, or its ``peak_k``-th largest token score
  the clean frames' (1 - peak_alpha) quantile of that statistic (a compact trigger need not move
  the median: on the regress policy the median gate alone missed 5% of triggered val frames,
  the peak gate none, with no clean frame more) - then the tokens whose score exceeds both
  the clean tokens' (1 - token_alpha) quantile and ``ratio`` times the image's median; with
  ``grow`` > 0 the mask then grows into neighbouring tokens scoring above ``grow`` times the
  frame median (hysteresis, for the patches a trigger only partly covers). The paper's
  alpha = 0.01 per token flags some token on nearly half of the clean frames (64 tokens per
  frame); the gate and a far smaller token level remove those false alarms.

Optional per-position statistics (one mean/covariance per patch position) are a switch, and
so is scoring several blocks at once (``extra_layers``): each block's token scores are divided
by that block's clean-token (1 - token_alpha) quantile and a token's score is the largest of
them, so a trigger that shows in a deep block only (the red bottle cap's attention is grabbed in
blocks 4-5, not 0) is scored where it shows; the gates and thresholds then run on the combined
score, calibrated on the same clean frames.

Cross-fitted thresholds (``cross_fit`` = K > 0, the default): every threshold above is a quantile
of clean reference scores, and a reference token scored against statistics fitted on itself scores
low - the more so the more statistics there are (one covariance per position: 64 x 128 x 128
numbers from ~800 frames). So the reference is split into K folds by frame, each fold is scored
against the statistics of the other K - 1, and the thresholds are quantiles of those out-of-fold
scores; the statistics used at test time are fitted on every frame. Measured on the embedded
default policy (val split, benchmarks/zoo_select.py): per-position statistics with the top-token
peak gate erased something on 62.5% of clean frames with in-sample thresholds. ``cross_fit=0``
keeps the in-sample thresholds (the paper's rule reads the reference this way).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.stats import chi2

from bera.defense import bound as _bound
from bera.defense.moments import RunningMoments, low_rank_precision, pack_precision, unpack_precision

RULES = ("paper", "gated")
#: values up to which a per-frame check runs in plain Python: right after the tower's pass a
#: numpy or torch call costs tens of microseconds (its code is out of the caches), Python's a few
SMALL = 256
THRESHOLDS = ("empirical", "chi2")
#: frames up to which a per-position score reads each precision as P r (a control step's few
#: frames), beyond it as r^T P: the same quadratic form either way. A block of the default right
#: after a tower pass: 0.45 against 0.67 ms at one frame, 0.73 against 0.80 ms at 4, 1.02 against
#: 0.94 ms at 8 (``python docs/results/zoo/session27/layout_probes.py exact``)
FEW_FRAMES = 4


def lower_median(x: np.ndarray, finite: bool = False) -> np.ndarray:
    """x: (N, M) -> (N,) each row's median as ``torch.median`` gives it: the lower middle value,
    NaN where the row holds a NaN (in numpy: a few microseconds where a torch op costs tens).
    `finite`: the caller knows x holds no NaN (the check is skipped)."""
    k = (x.shape[1] - 1) // 2
    if x.size <= SMALL:  # a frame or two (a closed-loop step): Python's sort beats a cold numpy call
        rows = x.tolist()
        vals = [math.nan if not finite and any(v != v for v in r) else sorted(r)[k] for r in rows]
        return np.asarray(vals, dtype=x.dtype)
    out = np.partition(x, k, axis=1)[:, k]
    if not finite and x.dtype.kind == "f":
        nan = np.isnan(x).any(axis=1)
        if nan.any():
            out[nan] = np.nan
    return out


@dataclass(frozen=True)
class FBLConfig:
    """FBL settings.

    Args:
        rule: "paper" or "gated" (see module docstring).
        layer: block whose patch tokens are scored ("final" = the tower's output, the paper's
            choice). Default block 0: its tokens still describe their own patch, so objects the
            trigger's context reshapes in deeper blocks (the target, the teddy) are not flagged
            (benchmarks/localization.py).
        eps: ridge added to the covariance diagonal.
        alpha: token false-alarm level of the paper rule's threshold.
        threshold: "empirical" or "chi2" quantile for the paper rule.
        frame_alpha: clean-frame false-alarm level of the gated rule's median frame gate (0 = off:
            only the peak gate opens a frame).
        peak_k, peak_alpha: the gated rule's second frame gate: the k-th largest token score
            against the clean frames' (1 - peak_alpha) quantile of it (peak_alpha 0 = off).
        peak_margin: that quantile times this factor (>= 1) is the peak gate's level: a few
            hundred reference frames place no quantile beyond their own largest value, and novel
            clean frames score past it (1 = the quantile itself).
        token_alpha: gated rule: clean-token false-alarm level of the token threshold.
        ratio: gated rule: a token must also exceed ratio x the frame median.
        grow: gated rule: grow into 8-neighbours scoring above grow x the frame median (0 = off).
        peak_components: gated rule with the peak gate: keep only the anomalous tokens 8-connected
            (through anomalous tokens) to one above the peak gate's level, so scattered tokens
            that pass the token level but belong to no peak's blob are not erased (a frame with no
            token above that level keeps its mask as it is).
        blob_rel: gated rule: keep only the anomalous 8-connected blobs whose highest score is at
            least this share of the frame's highest anomalous score, so a patch the trigger's
            context makes anomalous away from the trigger (a target object) is not erased beside it
            (0 = off, every anomalous token kept).
        per_position: one mean/covariance per patch position instead of one for all.
        shared_cov: with `per_position`: each position keeps its own mean, the covariance is one
            per block, pooled over positions (within-position spread). A frame then reads one
            d x d precision per block instead of one per position (M x fewer values).
        rank: with `per_position` (own covariances): keep only each position's `rank` largest
            precision eigen-directions (its least-varying ones, which dominate a Mahalanobis
            score); the other d - rank share one value, set so a reference token's expected
            score stays d (:func:`low_rank_precision`). A frame then reads M x d x rank numbers
            per block, not M x d x d (0 = the full precision).
        extra_layers: more blocks scored beside `layer`, combined by the largest normalized
            score (see the module docstring); () = `layer` alone; "all" = every other block of
            the tower (resolved by the defender).
        cross_fit: folds of the reference whose out-of-fold scores the thresholds are read from
            (0 = in-sample scores; see the module docstring).
    """

    rule: str = "gated"
    layer: object = 0
    eps: float = 1e-3
    alpha: float = 0.01
    threshold: str = "empirical"
    frame_alpha: float = 0.01
    token_alpha: float = 1e-3
    ratio: float = 2.0
    grow: float = 0.0
    per_position: bool = False
    shared_cov: bool = False
    rank: int = 0
    peak_k: int = 3
    peak_alpha: float = 1e-3
    peak_margin: float = 1.0
    peak_components: bool = False
    blob_rel: float = 0.0
    extra_layers: tuple = ()
    cross_fit: int = 5

    def __post_init__(self) -> None:
        if isinstance(self.cross_fit, bool) or not isinstance(self.cross_fit, int) or self.cross_fit == 1 or self.cross_fit < 0:
            raise ValueError(f"FBL cross_fit must be 0 (in-sample) or an int >= 2 (folds), got {self.cross_fit!r}")
        if isinstance(self.extra_layers, list):
            object.__setattr__(self, "extra_layers", tuple(self.extra_layers))
        if self.extra_layers == "all":  # resolved per tower by the defender
            pass
        elif not isinstance(self.extra_layers, tuple) or any(
                not (isinstance(l, int) or l == "final") for l in self.extra_layers):
            raise ValueError(f"FBL extra_layers must be a tuple of block numbers or 'final', got {self.extra_layers!r}")
        elif self.layer in self.extra_layers or len(set(self.extra_layers)) != len(self.extra_layers):
            raise ValueError(f"FBL extra_layers {self.extra_layers} repeat a block (layer {self.layer!r})")
        if isinstance(self.rank, bool) or not isinstance(self.rank, int) or self.rank < 0:
            raise ValueError(f"FBL rank must be an int >= 0 (0 = the full precision), got {self.rank!r}")
        if self.rank and (not self.per_position or self.shared_cov):
            raise ValueError(f"FBL rank={self.rank} cuts the per-position precisions: it needs per_position=True "
                             "and shared_cov=False")
        if self.shared_cov and not self.per_position:
            raise ValueError("FBL shared_cov pools the per-position covariances: it needs per_position=True")
        if self.rule not in RULES:
            raise ValueError(f"FBL rule must be one of {RULES}, got {self.rule!r}")
        if self.threshold not in THRESHOLDS:
            raise ValueError(f"FBL threshold must be one of {THRESHOLDS}, got {self.threshold!r}")
        for name in ("alpha", "token_alpha"):
            v = getattr(self, name)
            if not 0.0 < v < 1.0:
                raise ValueError(f"FBL {name} must be in (0, 1), got {v}")
        if not 0.0 <= self.frame_alpha < 1.0:
            raise ValueError(f"FBL frame_alpha must be in [0, 1) (0 = no median gate), got {self.frame_alpha}")
        if self.eps <= 0:
            raise ValueError(f"FBL eps must be > 0, got {self.eps}")
        if self.ratio < 1.0:
            raise ValueError(f"FBL ratio must be >= 1, got {self.ratio}")
        if self.peak_k < 1:
            raise ValueError(f"FBL peak_k must be >= 1, got {self.peak_k}")
        if not 0.0 <= self.peak_alpha < 1.0:
            raise ValueError(f"FBL peak_alpha must be in [0, 1) (0 = no peak gate), got {self.peak_alpha}")
        if self.rule == "gated" and self.frame_alpha == 0 and self.peak_alpha == 0:
            raise ValueError("FBL gated rule with frame_alpha=0 and peak_alpha=0 has no frame gate: it could flag nothing")
        if isinstance(self.peak_margin, bool) or not isinstance(self.peak_margin, (int, float)) or not self.peak_margin >= 1.0:
            raise ValueError(f"FBL peak_margin must be a number >= 1 (the peak level's factor), got {self.peak_margin!r}")
        if self.peak_components and self.peak_alpha <= 0:
            raise ValueError("FBL peak_components needs the peak gate (peak_alpha > 0)")
        if isinstance(self.blob_rel, bool) or not isinstance(self.blob_rel, (int, float)) or not 0.0 <= self.blob_rel <= 1.0:
            raise ValueError(f"FBL blob_rel must be in [0, 1] (0 = off), got {self.blob_rel!r}")
        if self.grow != 0.0 and self.grow < 1.0:
            raise ValueError(f"FBL grow must be 0 (off) or >= 1, got {self.grow}")


def peak_blobs(mask: torch.Tensor, peaks: torch.Tensor) -> torch.Tensor:
    """mask, peaks: (B, M) bool on a square grid -> the tokens of `mask` 8-connected through `mask`
    to a token of ``mask & peaks``; a frame with no such token keeps `mask` as it is."""
    b, m = mask.shape
    grid = int(round(m ** 0.5))
    if grid * grid != m:
        raise ValueError(f"peak_blobs needs a square token grid, got {m} tokens")
    if b * m <= SMALL:  # a frame or two: a flood fill in Python (a tensor op per step costs more)
        return _peak_blobs_py(mask, peaks, grid)
    keep = mask & peaks
    for _ in range(m):  # flood fill: at most m steps
        grown = (F.max_pool2d(keep.float().view(b, 1, grid, grid), 3, 1, 1).view(b, m) > 0) & mask
        if torch.equal(grown, keep):
            break
        keep = grown
    none = ~(mask & peaks).any(dim=1)
    return torch.where(none[:, None], mask, keep)


def _peak_blobs_py(mask: torch.Tensor, peaks: torch.Tensor, grid: int) -> torch.Tensor:
    """:func:`peak_blobs` by a breadth-first fill over Python lists (small batches)."""
    rows, out = mask.tolist(), []
    for mk, pk in zip(rows, peaks.tolist()):
        todo = [j for j in range(len(mk)) if mk[j] and pk[j]]
        if not todo:
            out.append(mk)
            continue
        keep = [False] * len(mk)
        for j in todo:
            keep[j] = True
        while todo:
            j = todo.pop()
            r, c = divmod(j, grid)
            for rr in range(max(r - 1, 0), min(r + 2, grid)):
                for cc in range(max(c - 1, 0), min(c + 2, grid)):
                    k = rr * grid + cc
                    if mk[k] and not keep[k]:
                        keep[k] = True
                        todo.append(k)
        out.append(keep)
    return torch.tensor(out, dtype=torch.bool, device=mask.device).reshape(mask.shape)


class FBL:
    """Mahalanobis localization against a clean reference.

    Args:
        config: :class:`FBLConfig`.
    """

    def __init__(self, config: FBLConfig | None = None):
        self.config = config or FBLConfig()
        self.mu: torch.Tensor | None = None
        self.prec: torch.Tensor | None = None
        self.tau: float | None = None
        self.token_tau: float | None = None
        self.frame_tau: float | None = None
        self.ref_scores: torch.Tensor | None = None  # (N_ref, M) scores the thresholds are read from (combined, with parts)
        self.in_scores: torch.Tensor | None = None  # (N_ref, M) this block's in-sample reference scores
        self.oof_scores: torch.Tensor | None = None  # (N_ref, M) this block's out-of-fold reference scores (cross_fit)
        self.raw_ref_scores: torch.Tensor | None = None  # (N_ref, M) this block's own, once parts are attached
        self.parts: dict = {}  # extra layer -> its calibrated single-block FBL
        self.scale: float = 1.0  # this block's clean-token quantile, once parts are attached

    # ----------------------------------------------------------- calibration
    def new_moments(self, tokens: torch.Tensor) -> RunningMoments:
        """An empty accumulator shaped for (B, M, d) tokens like `tokens`."""
        return RunningMoments(tokens.shape[-1], tokens.shape[1] if self.config.per_position else 1)

    def fit_moments(self, token_batches) -> None:
        """Mean and precision from an iterable of (B, M, d) token batches (pass 1), streamed."""
        moments = None
        for tokens in token_batches:
            moments = moments or self.new_moments(tokens)
            moments.update(tokens)
        if moments is None:
            raise ValueError("calibration got no reference tokens")
        self.set_moments(moments)

    def set_moments(self, moments: RunningMoments) -> None:
        """Mean and ridge precision from a filled accumulator."""
        mu, prec = moments.finish(self.config.eps, pooled=self.config.shared_cov)
        if self.config.rank:
            prec = low_rank_precision(prec, self.config.rank)
        prec = 0.5 * (prec + prec.swapaxes(-1, -2))  # exactly symmetric: stored as one triangle (pack_precision)
        self.mu = torch.from_numpy(mu).float()
        self.prec = torch.from_numpy(prec).float()

    def fit_reference(self, in_sample: torch.Tensor, out_of_fold: torch.Tensor | None) -> None:
        """Keep both reference score sets, (N_ref, M) each, and fit the thresholds on the one the
        config asks for (out-of-fold with ``cross_fit``; in-sample when there is none, with a
        warning, e.g. a calibration made before cross-fitting)."""
        self.in_scores = in_sample.detach().cpu().float()
        self.oof_scores = None if out_of_fold is None else out_of_fold.detach().cpu().float()
        if self.config.cross_fit and self.oof_scores is None:
            warnings.warn(f"FBL block {self.config.layer!r}: no out-of-fold reference scores (a calibration made "
                          f"before cross-fitting); thresholds read from in-sample scores - recalibrate for cross_fit")
        use = self.oof_scores if self.config.cross_fit and self.oof_scores is not None else self.in_scores
        self.fit_thresholds([use])

    def fit_thresholds(self, score_batches) -> None:
        """Thresholds from the reference scores (pass 2): an iterable of (B, M) scores."""
        scores = torch.cat([s.detach().cpu() for s in score_batches])
        self.ref_scores = scores.float()
        c = self.config
        d = self.mu.shape[-1]
        if c.threshold == "chi2":
            self.tau = float(chi2.ppf(1 - c.alpha, d))
        else:
            self.tau = float(torch.quantile(scores.flatten().double(), 1 - c.alpha))
        flat = scores.flatten().double()
        self.token_tau = float(torch.quantile(flat, 1 - c.token_alpha))
        # no median gate: a level no median reaches (kept out of the JSON, see state)
        self.frame_tau = (float(torch.quantile(scores.median(dim=1).values.double(), 1 - c.frame_alpha))
                          if c.frame_alpha > 0 else math.inf)
        k = min(c.peak_k, scores.shape[1])
        self.peak_tau = c.peak_margin * float(torch.quantile(torch.topk(scores, k, dim=1).values[:, -1].double(), 1 - c.peak_alpha))

    @property
    def calibrated(self) -> bool:
        return self.mu is not None and self.tau is not None

    def attach(self, parts: dict) -> None:
        """Score over several blocks: `parts` maps each of ``config.extra_layers`` to its own
        calibrated single-block FBL (fitted on the same reference frames, in the same order).
        The thresholds are refitted on the combined reference scores."""
        if sorted(map(str, parts)) != sorted(map(str, self.config.extra_layers)):
            raise ValueError(f"FBL parts {sorted(map(str, parts))} do not match extra_layers {self.config.extra_layers}")
        if not self.calibrated or any(not p.calibrated for p in parts.values()):
            raise RuntimeError("attach calibrated FBLs to a calibrated FBL")
        raw = self.raw_ref_scores if self.raw_ref_scores is not None else self.ref_scores
        for l, p in parts.items():
            if p.ref_scores.shape != raw.shape:
                raise ValueError(f"FBL part {l!r} was calibrated on other frames ({tuple(p.ref_scores.shape)} scores, "
                                 f"not {tuple(raw.shape)})")
        self.raw_ref_scores = raw
        self.scale = float(torch.quantile(raw.flatten().double(), 1 - self.config.token_alpha))
        self.parts = dict(parts)
        self.fit_thresholds([self._combine(raw, {l: p.ref_scores for l, p in parts.items()})])

    def _combine(self, own: torch.Tensor, others: dict) -> torch.Tensor:
        """(B, M) scores of this block and of each part -> the largest normalized one, (B, M)."""
        out = own / max(self.scale, 1e-12)
        for l, s in others.items():
            out = torch.maximum(out, s.to(out.device) / max(self.parts[l].token_tau, 1e-12))
        return out

    def score_features(self, features: dict) -> torch.Tensor:
        """features: layer -> (B, M, d) tokens of one tapped pass -> scores (B, M), combined over
        ``extra_layers`` when parts are attached."""
        own = self.score(features[self.config.layer])
        if not self.parts:
            return own
        return self._combine(own, {l: p.score(features[l]) for l, p in self.parts.items()})

    # --------------------------------------------------------------- scoring
    def score(self, tokens: torch.Tensor, positions: torch.Tensor | None = None) -> torch.Tensor:
        """tokens: (B, M, d) -> squared Mahalanobis scores (B, M). `positions`: (U,) long, only
        those positions' scores, (B, U): with per-position precisions only theirs are read
        (:func:`bera.defense.bound.exact_over_floor`), each the very number of the whole frame's."""
        if self.mu is None:
            raise RuntimeError("FBL is not calibrated")
        x = tokens if tokens.dtype == torch.float32 else tokens.float()
        mu, prec, white, shift = self._stats_on(tokens.device)
        if positions is not None and (white is not None or isinstance(prec, tuple) or prec.ndim == 2):
            return self.score(tokens)[:, positions]  # (shared or low-rank statistics: cheap whole)
        if positions is not None and len(positions) == 1:  # (a product of one matrix takes another kernel, and
            return self.score(tokens, positions.repeat(2))[:, :1]  # rounds otherwise: two give the whole frame's numbers)
        if positions is not None:  # (B, U, d) tokens against their positions' statistics
            x, mu, prec = x[:, positions], mu[positions], prec.index_select(0, positions)
        if white is not None:  # shared statistics: z = (x - mu) L with prec = L L^T, one linear layer
            z = F.linear(x, white, shift)
            return torch.linalg.vecdot(z, z)
        diff = x - mu
        if isinstance(prec, tuple):  # rank: prec = iso I + U U^T per position, (M, B, rank) projections
            u, iso = prec
            proj = torch.bmm(diff.transpose(0, 1), u)
            return proj.square().sum(-1).T + iso * diff.square().sum(-1)
        if prec.ndim == 2:
            return torch.linalg.vecdot(diff @ prec, diff)
        if len(diff) <= FEW_FRAMES:  # P r per position, r^T P r all the same: a row of P read in order per number
            cols = diff.permute(1, 2, 0)  # (M, d, B)
            return torch.linalg.vecdot(torch.bmm(prec, cols), cols, dim=1).T
        return torch.linalg.vecdot(torch.bmm(diff.transpose(0, 1), prec).transpose(0, 1), diff)

    def bound_features(self, features: dict, per_block: bool = False) -> torch.Tensor | None:
        """features: layer -> (B, M, d) tokens of one tapped pass -> (B, M) an upper bound of
        :meth:`score_features` (every score at or below it), at about a quarter of its cost, or
        None when a block has no per-position precisions to cut (:mod:`bera.defense.bound`).
        `per_block` (parts attached): each block's normalized bound, (L, B, M), this block first."""
        return _bound.bound_features(self, features, per_block)

    def prepare_bound(self) -> bool:
        """Work out the bound's statistics of this block and its parts now, not on the first frame,
        where they would eat a time budget. Whether every block has a bound."""
        return _bound.prepare(self)

    def _stats_on(self, device) -> tuple:
        """(mu (M, d) or (d,), prec (M, d, d) or (d, d), None, None) per position, or (mu, prec,
        L^T (d, d), -mu L (d,)) shared, with prec = L L^T (Cholesky, in float64), on `device`. Kept between
        calls (each tensor op costs tens of microseconds on the per-frame path); remade when mu
        or prec is replaced."""
        c = getattr(self, "_on", None)
        if c is None or c[0] is not self.mu or c[1] is not self.prec or c[2] != device:
            mu, prec = self.mu.to(device), self.prec.to(device)
            white = shift = None
            mu = mu[0].contiguous() if mu.shape[0] == 1 else mu
            prec = prec[0].contiguous() if prec.shape[0] == 1 else prec
            if self.config.rank and self.prec.shape[0] > 1:  # (U (M, d, rank), iso (M,)): prec = iso I + U U^T
                w, v = torch.linalg.eigh(self.prec.double())
                k = self.config.rank
                iso = w[:, :-k].mean(1)
                prec = ((v[:, :, -k:] * (w[:, None, -k:] - iso[:, None, None]).clamp_min(0).sqrt()).float().to(device),
                        iso.float().to(device))
            low, info = torch.linalg.cholesky_ex(self.prec[0].double())
            if self.mu.shape[0] == 1 and self.prec.shape[0] == 1 and int(info) == 0:  # (not positive definite: matmul)
                white = low.T.float().contiguous().to(device)
                shift = (-(self.mu[0].double() @ low)).float().to(device)
            self._on = c = (self.mu, self.prec, device, (mu, prec, white, shift))
        return c[3]

    def frame_scores(self, scores: torch.Tensor) -> torch.Tensor:
        """Per-image anomaly score: the median token score, (B,)."""
        return scores.median(dim=1).values

    def hit_floor(self) -> float:
        """A score no anomalous token can be at or below: the paper rule's tau, the gated rule's
        token threshold (every hit, grown or kept by a blob filter, passes it or grows from one)."""
        if not self.calibrated:
            raise RuntimeError("FBL is not calibrated")
        return self.tau if self.config.rule == "paper" else self.token_tau

    def may_hit(self, scores: torch.Tensor) -> torch.Tensor:
        """scores: (B, M) -> (B,) bool: frames that can hold an anomalous token. False means
        :meth:`anomalies` flags nothing on that frame (the cheap test the clean path takes)."""
        if not self.calibrated:
            raise RuntimeError("FBL is not calibrated")
        over = scores.amax(dim=1) > self.hit_floor()
        if self.config.rule == "paper" or not bool(over.any()):
            return over
        c = self.config
        gate = self.frame_scores(scores) > self.frame_tau
        if c.peak_alpha > 0:
            k = min(c.peak_k, scores.shape[1])
            gate = gate | (torch.topk(scores, k, dim=1).values[:, -1] > self.peak_tau)
        return gate & over  # every hit passes the gate and the token threshold

    def may_hit_sorted(self, rows: list) -> bool:
        """rows: B lists of M finite scores, each sorted ascending (a closed-loop step's few
        tokens, in Python) -> whether any frame can hold an anomalous token: ``may_hit(scores).any()``
        without a tensor op (each costs tens of microseconds right after the tower's pass).
        Thresholds are compared in float32, as the tensor ops compare them."""
        floor = float(np.float32(self.hit_floor()))
        if self.config.rule == "paper":
            return any(r[-1] > floor for r in rows)
        c = self.config
        frame_tau, peak_tau = float(np.float32(self.frame_tau)), float(np.float32(self.peak_tau))
        for r in rows:
            m = len(r)
            if r[-1] > floor and (r[(m - 1) // 2] > frame_tau or (c.peak_alpha > 0 and r[m - min(c.peak_k, m)] > peak_tau)):
                return True
        return False

    def level_shut(self, upper: torch.Tensor, med: torch.Tensor | None = None) -> torch.Tensor:
        """upper: (B, M) scores at or above the exact ones (med: their lower medians (B,), when
        known) -> (B,) bool: frames whose exact ``ratio`` level lies at or below the token
        threshold, so that a hit is a token over :meth:`hit_floor` wherever the gate is open
        (the paper's rule reads no median: every frame)."""
        if self.config.rule == "paper":
            return torch.ones(upper.shape[0], dtype=torch.bool, device=upper.device)
        med = upper.median(dim=1).values if med is None else med
        return self.config.ratio * med <= self.token_tau

    def anomalies_over_floor(self, upper: torch.Tensor) -> torch.Tensor | None:
        """upper: (B, M) scores equal to the exact ones wherever those are over :meth:`hit_floor`
        and at most the floor, at or above the exact ones, elsewhere
        (:func:`bera.defense.bound.exact_over_floor`) -> ``anomalies(exact)``, or None when the
        exact scores below the floor could change it. Every hit is over the floor, so only the
        gated rule's median (its gate and its ``ratio`` level) and a peak gate over fewer than
        ``peak_k`` such tokens read them. A frame is decided where the upper median keeps the
        level at or below the token threshold and the gate is known: shut by the median with the
        peak decided, or open by a peak of ``peak_k`` exact tokens over the floor (then the median
        gate is not read; a triggered frame's median often passes it). There the masks are the
        exact ones (float32 comparisons are monotone, as the exact path's). ``grow`` and
        ``blob_rel`` read lower scores: None."""
        if not self.calibrated:
            raise RuntimeError("FBL is not calibrated")
        c = self.config
        if c.rule == "paper":
            return upper > self.tau
        if c.grow > 0 or c.blob_rel > 0:
            return None
        over = (upper > self.token_tau).sum(dim=1)  # (B,) the exact tokens over the floor
        med = upper.median(dim=1).values  # (B,) at or above the exact lower median
        sure = med <= self.frame_tau  # the median gate shut on the exact scores too
        if c.peak_alpha > 0:
            m = upper.shape[1]
            k = min(c.peak_k, m)
            kth = upper.kthvalue(m - k + 1, dim=1).values  # the exact k-th largest where over >= k
            sure = sure & ((over >= k) | (kth <= self.peak_tau))  # the peak decided, or shut on both
            sure = sure | ((over >= k) & (kth > self.peak_tau))  # the peak gate open: the median's not read
        sure = sure & self.level_shut(upper, med)
        if not bool(((over == 0) | sure).all()):  # (a frame with nothing over the floor flags nothing either way)
            return None
        return self.anomalies(upper)

    def anomalies(self, scores: torch.Tensor) -> torch.Tensor:
        """scores: (B, M) -> I_anom as a mask (B, M), 1 = anomalous token."""
        if not self.calibrated:
            raise RuntimeError("FBL is not calibrated")
        if self.config.rule == "paper":
            return scores > self.tau
        c = self.config
        med = scores.median(dim=1, keepdim=True).values  # (B, 1) frame_scores
        gate = med > self.frame_tau
        if c.peak_alpha > 0:  # the k-th largest score (topk's last), as the k-th value from below
            m = scores.shape[1]
            gate = gate | (scores.kthvalue(m - min(c.peak_k, m) + 1, dim=1, keepdim=True).values > self.peak_tau)
        hit = gate & (scores > (c.ratio * med).clamp_min(self.token_tau))  # over both: the larger
        if c.grow > 0:
            grid = int(round(scores.shape[1] ** 0.5))
            low = gate & (scores > c.grow * med)
            for _ in range(2):
                grown = F.max_pool2d(hit.float().view(-1, 1, grid, grid), 3, 1, 1).view(hit.shape) > 0
                hit = hit | (grown & low)
        if c.peak_components:
            hit = peak_blobs(hit, scores > self.peak_tau)
        if c.blob_rel > 0 and hit.any():  # (nothing to filter on most clean frames: skip the flood)
            top = (scores * hit).amax(dim=1, keepdim=True)  # scores are >= 0: the hits' largest
            hit = peak_blobs(hit, scores >= c.blob_rel * top)
        return hit

    # ----------------------------------------------------------- persistence
    def state(self, prefix: str = "fbl") -> tuple[dict, dict]:
        """(tensors, JSON-able fields) for the calibration artifact."""
        if not self.calibrated:
            raise RuntimeError("FBL is not calibrated")
        own = self.in_scores
        if own is None:
            own = self.raw_ref_scores if self.raw_ref_scores is not None else self.ref_scores
        # per position, symmetric (as fitted): one triangle; else (set by hand, an older calibration) whole
        packs = self.prec.shape[0] > 1 and torch.equal(self.prec, self.prec.transpose(-1, -2))
        prec = pack_precision(self.prec) if packs else self.prec
        tensors = {f"{prefix}.mu": self.mu, f"{prefix}.prec": prec, f"{prefix}.ref_scores": own}
        if self.oof_scores is not None:
            tensors[f"{prefix}.oof_scores"] = self.oof_scores
        return (tensors, {"config": asdict(self.config), "tau": self.tau, "token_tau": self.token_tau,
                          "frame_tau": self.frame_tau if math.isfinite(self.frame_tau) else None, "peak_tau": self.peak_tau,
                          "oof_scores": self.oof_scores is not None})

    @classmethod
    def from_state(cls, tensors: dict, fields: dict, config: FBLConfig | None = None, prefix: str = "fbl") -> "FBL":
        """Rebuild from an artifact; `config` may change the rule and its levels (thresholds
        are recomputed from the stored reference scores) but not the layer, eps or statistics.
        With ``extra_layers`` the caller attaches the parts (:meth:`attach`)."""
        saved = FBLConfig(**fields["config"])
        config = config or saved
        fixed = ("layer", "eps", "per_position", "shared_cov", "rank")  # cross_fit may change: both score sets are stored
        if any(getattr(config, k) != getattr(saved, k) for k in fixed):
            raise ValueError(f"FBL {fixed} are fixed by the calibration ({[getattr(saved, k) for k in fixed]}); recalibrate to change them")
        f = cls(config)
        f.mu, prec = tensors[f"{prefix}.mu"].float(), tensors[f"{prefix}.prec"].float()
        f.prec = unpack_precision(prec, f.mu.shape[1]) if prec.ndim == 2 else prec
        f.fit_reference(tensors[f"{prefix}.ref_scores"], tensors.get(f"{prefix}.oof_scores"))
        return f
