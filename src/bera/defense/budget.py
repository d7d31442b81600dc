"""How much memory a Bera calibration needs, and how it is laid out to fit.

Per-position FBL statistics (the default rules, :mod:`bera.defense.rules`) keep one d x d
covariance per patch position and block. On the embedded 6-block tower (64 positions, d = 128)
that is small; on the towers VLAs use it is not: DINOv2-S/14 at 224 px has 12 blocks of 256
positions at d = 384, ViT-B/16 12 blocks of 196 at d = 768. Cross-fitting (``cross_fit`` K folds,
fbl.py) needs K fold accumulators per statistic, in float64.

:meth:`bera.defense.bera.BeraDefender.calibrate` takes one of two layouts, both giving the same
numbers (the same float operations in the same order):

* ``"stream"``: every statistic's fold accumulators at once, two passes of the tower over the
  reference frames (features never kept). Peak: every statistic's accumulators together.
* ``"cache"``: one pass of the tower, the tapped features of every reference frame kept in
  float32, then the statistics fitted one at a time. Peak: the features plus one statistic's
  accumulators plus every fitted precision.

``"auto"`` takes the layout with the smaller peak; a calibration whose smaller peak exceeds the
budget (half the machine's physical memory unless given) is refused with an error naming the
sizes, before any accumulator is allocated.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

STRATEGIES = ("auto", "stream", "cache")


class BudgetError(ValueError):
    """A calibration that needs more memory than its budget (the message names the sizes)."""


def physical_memory_bytes() -> int | None:
    """This machine's physical memory, or None where the OS does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def default_budget() -> int | None:
    """Half the physical memory (None: no limit known)."""
    mem = physical_memory_bytes()
    return None if mem is None else mem // 2


@dataclass(frozen=True)
class Statistic:
    """One FBL statistic to fit: `positions` statistics of `dim` x `dim` (1 = global)."""

    key: str
    positions: int
    dim: int

    def matrix_numbers(self) -> int:
        return self.positions * self.dim * self.dim


def stream_bytes(stats: list[Statistic], folds: int) -> int:
    """Peak of the "stream" layout: K fold accumulators + their total (float64) and K held-out
    precisions (float32) of every statistic at once, plus the fitted precisions."""
    return sum(s.matrix_numbers() * (8 * (folds + 1) + 4 * folds + 4) for s in stats)


def cache_bytes(stats: list[Statistic], folds: int, frames: int, feature_numbers: int) -> int:
    """Peak of the "cache" layout: `frames` x `feature_numbers` float32 features kept, one
    statistic's accumulators and held-out precisions at a time, and every fitted precision."""
    one = max((s.matrix_numbers() * (8 * (folds + 1) + 4 * folds) for s in stats), default=0)
    return 4 * frames * feature_numbers + one + sum(4 * s.matrix_numbers() for s in stats)


def plan(stats: list[Statistic], folds: int, frames: int, feature_numbers: int, strategy: str = "auto",
         budget: int | None = None) -> tuple[str, dict]:
    """(layout, sizes) for a calibration; raises :class:`BudgetError` when the layout's peak exceeds `budget`.

    Args:
        stats: the statistics the calibration fits.
        folds: cross-fitting folds K.
        frames: reference frames; feature_numbers: float32 numbers of one frame's tapped features.
        strategy: "auto" (the smaller peak), "stream" or "cache".
        budget: bytes the calibration may use (None: no limit).
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"calibration strategy must be one of {STRATEGIES}, got {strategy!r}")
    sizes = {"stream": stream_bytes(stats, folds), "cache": cache_bytes(stats, folds, frames, feature_numbers)}
    layout = min(sizes, key=sizes.get) if strategy == "auto" else strategy
    if budget is not None and sizes[layout] > budget:
        big = max(stats, key=Statistic.matrix_numbers)
        raise BudgetError(
            f"this calibration needs about {gb(sizes[layout])} ({layout} layout; stream {gb(sizes['stream'])}, "
            f"cache {gb(sizes['cache'])}), over the budget of {gb(budget)}: {len(stats)} FBL statistics, the largest "
            f"{big.positions} positions x {big.dim} x {big.dim} ({big.key}), {folds} folds, {frames} frames. "
            f"Calibrate with one statistic for all positions (rules 'previous', or per_position=False), on fewer "
            f"blocks (FBLConfig.extra_layers), with fewer frames (cache layout), or pass a larger max_bytes")
    return layout, {**sizes, "layout": layout, "budget": budget}


def gb(n: int) -> str:
    return f"{n / 2**30:.1f} GiB"
