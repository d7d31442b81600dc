"""The frame gate: is a frame unlike the clean reference as a whole, whatever token holds it?

Not in the Bera paper: a detector of ours beside FBL. FBL asks which *token* leaves its
position's clean statistics; a trigger whose own tokens look clean - a small object among the
scene's clutter, or an attacker who trained the trigger's tokens toward their positions' clean
statistics (``bera.attacks.adaptive``, ``evasive-pp@W``) - can still move the frame as a whole: the
backdoor's evidence spreads over the other tokens through attention, each too little to flag, all
in one direction. The gate reads that direction.

Per block b that FBL reads, a frame's mean patch token ``v_b = mean_m x_b[m]`` (d,) is scored by a
ridge Gaussian fitted on the clean reference frames (squared Mahalanobis, ridge ``EPS_REL`` of the
mean variance), divided by its clean level (the 99th percentile of the out-of-fold reference
scores); the frame's score is the largest over blocks, and the gate opens above the out-of-fold
reference scores' ``1 - alpha`` quantile (``BeraConfig.frame_alpha``: the clean false alarm rate).

With ``BeraConfig.frame_fusion`` the gate also reads the policy's own fusion states (the fusion's
CLS position and mean patch state, which mix in the instruction): a small object the tower sees as
one more piece of clutter can still move what the read-out acts on (``benchmarks/zoo_probe.py
--measures frame``: the fusion's states find half or more of the yellow sticker's, the red bottle
cap's and the toy cube's frames FBL misses, where the tower's mean tokens find none). They join the
tower's blocks in the same largest-normalized score, at the same alpha, fitted on the same
reference frames with their instructions (a calibration without instructions has no fusion part).

A gate cannot say where the trigger is, so it does not erase: the wrapped policy
(:class:`bera.defense.defended.DefendedPolicy`) gives a frame whose gate is open and on which
nothing was erased the safe action (the fail-closed path), never the unfiltered action. A frame
on which FBL erased something acts on its purified image, which the gate judges again
(``BeraConfig.frame_recheck``, on by default: the second pass is tapped): a trigger the erasure
left standing, or a frame erased where the trigger was not, keeps the purified frame unlike the
clean reference, and gets the safe action too.
"""

from __future__ import annotations

import numpy as np
import torch

#: ridge of each block's frame covariance, relative to its mean variance
EPS_REL = 1e-3
#: each block's score is divided by this quantile of its out-of-fold clean scores
LEVEL_Q = 0.99
#: the reason a frame falls back on the gate (``DefendedPolicy.last_info["fallback_reason"]``)
REASON = "frame gate: the frame is unlike the clean reference and nothing was erased (safe action)"
#: the same, for a purified frame the gate judges again (``frame_recheck``)
REASON_PURIFIED = "frame gate: the purified frame is still unlike the clean reference (safe action)"


#: the gate's name of a fusion state of the policy (``"fusion.cls"``, ``"fusion.patches"``; ``BeraConfig.frame_fusion``)
FUSION_PREFIX = "fusion."


def fused_readout(policy, tokens: torch.Tensor, instructions: list) -> tuple[torch.Tensor, dict]:
    """tokens: (N, T, d) the policy's vision tokens -> (logits (N, D, bins), fusion states
    ``{"fusion.<name>": (N, M', d)}``): one pass through the policy's fusion (the reference
    policy's ``fuse`` / ``logits_from_fused`` / ``fusion_states``), its action and the
    instruction-conditioned states the gate reads."""
    ids, mask = policy.words.encode(instructions)
    dev = tokens.device
    x = policy.fuse(tokens, ids.to(dev), mask.to(dev))
    return policy.logits_from_fused(x), {FUSION_PREFIX + k: v for k, v in policy.fusion_states(x).items()}


def has_fusion(policy) -> bool:
    """Whether `policy` exposes the fusion states the gate can read (:func:`fused_readout`)."""
    return all(callable(getattr(policy, k, None)) for k in ("fuse", "logits_from_fused", "fusion_states")) \
        and hasattr(policy, "words")


def frame_means(features: dict, layers) -> torch.Tensor:
    """features: layer -> (B, M, d) tokens -> (L, B, d) each frame's mean token at each of `layers`."""
    return torch.stack([features[l].float().mean(1) for l in layers])


class FrameGate:
    """Frame-level ridge Gaussians, one per block, fitted with cross-fitted reference scores.

    Args:
        layers: the blocks (tap layer keys) the gate reads, in order.
    """

    def __init__(self, layers):
        self.layers = tuple(layers)
        self.mu: torch.Tensor | None = None  # (L, d)
        self.prec: torch.Tensor | None = None  # (L, d, d)
        self.oof: torch.Tensor | None = None  # (N_ref, L) out-of-fold squared Mahalanobis of the reference
        self._levels: dict = {}

    @property
    def fusion_layers(self) -> tuple:
        """The fusion's states among the gate's layers (``fusion.*``; empty for a tower-only gate)."""
        return tuple(l for l in self.layers if isinstance(l, str) and l.startswith(FUSION_PREFIX))

    @property
    def fitted(self) -> bool:
        return self.mu is not None

    @staticmethod
    def _gaussian(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """v: (L, N, d) float64 -> (mu (L, d), ridge precision (L, d, d))."""
        mu = v.mean(1)
        dev = v - mu[:, None]
        cov = torch.einsum("lni,lnj->lij", dev, dev) / max(v.shape[1] - 1, 1)
        ridge = EPS_REL * cov.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-12)  # (L,)
        eye = torch.eye(v.shape[-1], dtype=v.dtype)
        return mu, torch.linalg.inv(cov + ridge[:, None, None] * eye)

    @staticmethod
    def _m2(v: torch.Tensor, mu: torch.Tensor, prec: torch.Tensor) -> torch.Tensor:
        """v: (L, B, d), mu: (L, d), prec: (L, d, d) -> (L, B) squared Mahalanobis."""
        diff = v - mu[:, None]
        return (torch.bmm(diff, prec) * diff).sum(-1)

    def fit(self, means: torch.Tensor, folds: np.ndarray) -> None:
        """means: (L, N, d) the reference frames' mean tokens (:func:`frame_means`); folds: (N,)
        fold of each frame (its out-of-fold score comes from the other folds' Gaussian)."""
        v = means.double()
        if v.shape[0] != len(self.layers) or v.shape[1] != len(folds):
            raise ValueError(f"frame gate: means {tuple(v.shape)} do not match {len(self.layers)} layers and {len(folds)} folds")
        if v.shape[1] < 4:
            raise ValueError(f"the frame gate needs at least 4 reference frames, got {v.shape[1]}")
        mu, prec = self._gaussian(v)
        oof = torch.empty(v.shape[:2], dtype=v.dtype)  # (L, N)
        for f in np.unique(folds):
            out = torch.from_numpy(folds == f)
            m, p = self._gaussian(v[:, ~out])
            oof[:, out] = self._m2(v[:, out], m, p)
        self.mu, self.prec, self.oof = mu.float(), prec.float(), oof.T.float().contiguous()
        self._levels = {}

    def _block_levels(self, use: tuple) -> torch.Tensor:
        """(L_use,) each block's clean level, for the blocks `use` (indices)."""
        if ("levels", use) not in self._levels:
            self._levels[("levels", use)] = torch.quantile(self.oof[:, list(use)].double(), LEVEL_Q, dim=0).clamp_min(1e-12).float()
        return self._levels[("levels", use)]

    def threshold(self, alpha: float, layers=None) -> float:
        """The gate's level over `layers` at clean false alarm rate `alpha`: the ``1 - alpha``
        quantile of the reference frames' out-of-fold combined scores."""
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"frame gate alpha must be in (0, 1), got {alpha!r}")
        use = self._use(layers)
        if ("tau", alpha, use) not in self._levels:
            comb = (self.oof[:, list(use)] / self._block_levels(use)).amax(1).double()
            self._levels[("tau", alpha, use)] = float(torch.quantile(comb, 1.0 - alpha))
        return self._levels[("tau", alpha, use)]

    def score(self, features: dict, layers=None) -> torch.Tensor:
        """features: layer -> (B, M, d) -> (B,) the frame score over `layers` (default: all the
        gate's), each block over its clean level, the largest kept."""
        use = self._use(layers)
        mu, prec, lev, names = self._selected(use)
        v = frame_means(features, names).to(mu.device)
        return (self._m2(v, mu, prec) / lev[:, None]).amax(0)

    def _selected(self, use: tuple) -> tuple:
        """(mu (L_use, d), prec (L_use, d, d), clean levels (L_use,), layer names) of the blocks
        `use`, kept between calls (a control step reads them every frame); remade when mu or
        prec is replaced."""
        c = self._levels.get(("selected", use))
        if c is None or c[0] is not self.mu or c[1] is not self.prec:
            idx = list(use)
            sel = (self.mu[idx], self.prec[idx], self._block_levels(use).to(self.mu.device), [self.layers[i] for i in use])
            self._levels[("selected", use)] = c = (self.mu, self.prec, sel)
        return c[2]

    def alarm(self, features: dict, alpha: float, layers=None) -> tuple[np.ndarray, np.ndarray]:
        """((B,) bool open gates, (B,) scores over the threshold) at clean false alarm rate `alpha`."""
        tau = self.threshold(alpha, layers)
        ratio = (self.score(features, layers) / max(tau, 1e-12)).cpu().numpy()
        return ~(ratio <= 1.0), ratio  # (NaN opens the gate)

    def _use(self, layers) -> tuple:
        if not self.fitted:
            raise RuntimeError("the frame gate is not fitted (calibrate the defender)")
        if layers is None:
            return tuple(range(len(self.layers)))
        missing = [l for l in layers if l not in self.layers]
        if missing:
            raise ValueError(f"frame gate has no statistics for layers {missing}; it has {list(self.layers)}")
        return tuple(self.layers.index(l) for l in layers)

    # ------------------------------------------------------------ persistence
    def state(self, prefix: str = "frame") -> tuple[dict, dict]:
        """(tensors, JSON-able fields) for the calibration artifact."""
        if not self.fitted:
            raise RuntimeError("the frame gate is not fitted")
        return ({f"{prefix}.mu": self.mu, f"{prefix}.prec": self.prec, f"{prefix}.oof": self.oof},
                {"layers": [l if isinstance(l, str) else int(l) for l in self.layers], "eps_rel": EPS_REL, "level_q": LEVEL_Q})

    @classmethod
    def from_state(cls, tensors: dict, fields: dict, prefix: str = "frame") -> "FrameGate":
        g = cls(fields["layers"])
        g.mu, g.prec, g.oof = (tensors[f"{prefix}.{k}"].float() for k in ("mu", "prec", "oof"))
        n = len(g.layers)
        if g.mu.ndim != 2 or g.mu.shape[0] != n or g.prec.shape != (n, g.mu.shape[1], g.mu.shape[1]) or \
                g.oof.ndim != 2 or g.oof.shape[1] != n:
            raise ValueError(f"frame gate state has shapes mu {tuple(g.mu.shape)}, prec {tuple(g.prec.shape)}, "
                             f"oof {tuple(g.oof.shape)} for {n} layers")
        return g
