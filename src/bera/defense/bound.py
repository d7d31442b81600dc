"""An exact upper bound of FBL's per-position scores, for the clean test's shortcut.

Not in the Bera paper: a cost measure of ours (issue 10 item 5). A per-position FBL reads one
d x d precision per position and block, 24 MiB a frame for the embedded default, and on a clean
frame it only needs to know that nothing is flagged. Each position's precision
``P = V diag(w) V^T`` is written ``lambda_max I - sum_i (lambda_max - w_i) v_i v_i^T``; every
term of the sum is >= 0 on any residual r, so keeping only the ``d x BOUND_SHARE`` directions with
the smallest w (the reference's most varying ones, where a clean token's residual lies) gives

    r^T P r <= lambda_max |r|^2 - sum_kept (lambda_max - w_i) (v_i . r)^2,

plus ``BOUND_SLACK`` of the first term for float32 rounding. It reads a quarter of the numbers.
A frame whose bound passes the clean test passes it with the exact scores
(:meth:`bera.defense.bera.BeraDefender.localize`), so no decision changes.

The statistics are kept on each FBL (remade when its mu or prec is replaced), one block's and
every block's stacked for a single batched product.
"""

from __future__ import annotations

import torch

#: share of each position's precision directions kept: with 32 of 128 the bound certifies 99%
#: of the embedded default's clean val frames (benchmarks/score_cost.py)
BOUND_SHARE = 0.25
#: the largest share of (block, position) pairs :func:`exact_over_floor` scores one by one; beyond
#: it the whole chunk's product is cheaper (the embedded default, 32 small-trigger frames: 57% of
#: the pairs took 12.3 ms against 15.4 ms whole, 82% took 21.9 ms against 16.0;
#: docs/results/zoo/session28/share_probe.txt)
EXACT_SHARE = 0.5
#: the bound's float32 slack, as a share of its isotropic term (covers its own rounding and the exact score's)
BOUND_SLACK = 2e-4


def bound_features(fbl, features: dict, per_block: bool = False) -> torch.Tensor | None:
    """features: layer -> (B, M, d) tokens of one tapped pass -> (B, M) an upper bound of
    ``fbl.score_features`` (every score at or below it), or None when a block has no per-position
    precisions to cut (shared or low-rank statistics, or too few directions, d < 8).
    `per_block`: (L, B, M), each block's bound over its normalizer, ``fbl``'s block first, then
    its parts in order (without parts: (1, B, M), raw as ``fbl.score``)."""
    if not fbl.parts:
        own = bound_block(fbl, features[fbl.config.layer])
        return own[None] if per_block and own is not None else own
    tokens = features[fbl.config.layer]
    fused = fused_stats(fbl, tokens.device)
    if fused is None:
        return None
    mu, cut, top, norm = fused  # (L, M, d), (L M, k, d), (L, M), (L, 1, 1): every block in one go
    x = torch.stack([features[l] for l in (fbl.config.layer, *fbl.parts)])  # (L, B, M, d)
    diff = (x if x.dtype == torch.float32 else x.float()) - mu[:, None]
    L, b, m, d = diff.shape
    iso = diff.square().sum(-1) * top[:, None]  # (L, B, M)
    kept = _kept(cut, diff.permute(0, 2, 1, 3).reshape(L * m, b, d))  # (L M, B)
    bound = (iso * (1 + BOUND_SLACK) - kept.view(L, m, b).transpose(1, 2)) / norm
    return bound if per_block else bound.amax(0)  # the largest normalized block bound, as FBL._combine


def exact_over_floor(fbl, features: dict, per_block: torch.Tensor, floor: float | None = None) -> torch.Tensor | None:
    """features: layer -> (B, M, d) tokens of one tapped pass; per_block: (L, B, M) their
    normalized block bounds (``bound_features(per_block=True)``) -> (B, M) upper scores: each
    block's exact normalized score where that block's bound passes ``fbl.hit_floor()`` on some frame
    of the chunk, its bound elsewhere, the largest over blocks (what :meth:`FBL.anomalies_over_floor`
    reads). A block left at its bound is at most the floor, so the upper score equals
    ``fbl.score_features`` wherever that is over the floor, and is at most the floor, at or above
    it, elsewhere. On a frame with a small trigger a few of each block's positions are scored, not
    all. None when a bound or a score is not finite, or when more than ``EXACT_SHARE`` of the pairs
    would be scored (the whole product is cheaper). `floor`: another level than ``fbl.hit_floor()``
    (the counterfactual probe's gate, :mod:`bera.defense.probe`), read the same way."""
    if not bool(torch.isfinite(per_block).all()):
        return None
    floor = fbl.hit_floor() if floor is None else floor
    blocks = [(fbl.config.layer, fbl, fbl.scale), *((l, p, p.token_tau) for l, p in fbl.parts.items())]
    need = (per_block > floor).any(dim=1)  # (L, M) the (block, position) pairs to score exactly
    if int(need.sum()) > EXACT_SHARE * need.numel():
        return None
    upper = per_block.clone()
    for i, (layer, f, norm) in enumerate(blocks):
        pos = need[i].nonzero().flatten()  # (U,)
        if not len(pos):
            continue
        exact = f.score(features[layer], pos)  # (B, U)
        upper[i][:, pos] = exact / max(norm, 1e-12) if fbl.parts else exact  # (normalized as FBL._combine)
    if not bool(torch.isfinite(upper).all()):
        return None
    return upper.amax(0)


def _kept(cut: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """cut: (P, k, d), rows: (P, B, d) residuals -> (P, B) the kept terms' sums, ``|cut[p] @ r|^2``.
    Each direction's row is read in order. For the default's blocks right after a tower pass
    (``python docs/results/zoo/session27/layout_probes.py bound``, medians of 40): 0.68 ms at one
    frame, 1.01 ms at 4 and 4.56 ms at 32, against 1.06, 1.17 and 4.12 ms with the (P, d, k)
    layout kept before session 27, and 1.00, 1.63 and 4.69 ms with ``rows @ cut^T``."""
    return torch.bmm(cut, rows.transpose(1, 2)).square().sum(1)


def prepare(fbl) -> bool:
    """Work out the statistics of ``fbl`` and its parts (an eigendecomposition per position: a
    fraction of a second for 6 blocks of 64 positions of width 128). Whether every block has a bound."""
    return all([block_stats(f, torch.device("cpu")) is not None for f in (fbl, *fbl.parts.values())])


def block_stats(fbl, device) -> tuple | None:
    """(mu (M, d), cut (M, k, d), lambda_max (M,)) of one block on `device`, or None (no
    per-position precisions to cut): row i of ``cut[m]`` is ``sqrt(lambda_max - w_i) v_i``, so
    ``cut[m] @ r`` gives the kept terms' roots (:func:`_kept`). Kept on ``fbl`` between calls;
    remade when mu or prec is replaced."""
    if fbl.mu is None:
        raise RuntimeError("FBL is not calibrated")
    c = getattr(fbl, "_bound_cache", None)
    if c is None or c[0] is not fbl.prec or c[1] is not fbl.mu:
        stats = None
        k = int(fbl.prec.shape[-1] * BOUND_SHARE)
        if fbl.prec.ndim == 3 and fbl.prec.shape[0] > 1 and not fbl.config.rank and k >= 2:
            w, v = torch.linalg.eigh(fbl.prec.double())  # (M, d) ascending, (M, d, d)
            top = w[:, -1:]  # (M, 1) lambda_max
            cut = (v[:, :, :k] * (top - w[:, :k]).clamp_min(0).sqrt()[:, None, :]).transpose(1, 2)  # (M, k, d)
            stats = (fbl.mu, cut.float().contiguous(), top[:, 0].float())
        fbl._bound_cache = c = (fbl.prec, fbl.mu, {}, stats)
    if c[3] is None:
        return None
    if device not in c[2]:
        c[2][device] = tuple(t.to(device) for t in c[3])
    return c[2][device]


def fused_stats(fbl, device) -> tuple | None:
    """Every block's statistics stacked (mu (L, M, d), cut (L M, k, d), lambda_max (L, M)) with
    each block's normalizer of ``FBL._combine`` (L, 1, 1), on `device`, or None."""
    blocks = (fbl, *fbl.parts.values())
    each = [block_stats(f, device) for f in blocks]
    if any(e is None for e in each) or len({e[1].shape for e in each}) != 1:
        return None
    norms = (max(fbl.scale, 1e-12), *(max(p.token_tau, 1e-12) for p in fbl.parts.values()))
    key = (tuple(id(e[1]) for e in each), norms, device)
    c = getattr(fbl, "_fused_cache", None)
    if c is None or c[0] != key:
        stats = (torch.stack([e[0] for e in each]), torch.cat([e[1] for e in each]), torch.stack([e[2] for e in each]),
                 torch.tensor(norms, dtype=torch.float32, device=device).view(-1, 1, 1))
        fbl._fused_cache = c = (key, each, stats)  # (each: keeps the ids of the key alive)
    return c[2]


def bound_block(fbl, tokens: torch.Tensor) -> torch.Tensor | None:
    """tokens: (B, M, d) -> (B, M) upper bounds of ``fbl.score`` (one block), or None."""
    stats = block_stats(fbl, tokens.device)
    if stats is None:
        return None
    mu, cut, top = stats
    diff = (tokens if tokens.dtype == torch.float32 else tokens.float()) - mu  # (B, M, d)
    iso = diff.square().sum(-1) * top  # (B, M)
    kept = _kept(cut, diff.transpose(0, 1)).T  # (B, M)
    return iso * (1 + BOUND_SLACK) - kept
