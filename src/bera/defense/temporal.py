"""The temporal prior of a closed-loop defended policy (issue 14, item 4).

In closed-loop control a camera sees nearly the same scene at every step, and a physical trigger
stays where it is. Bera's localization is cheap; its reconstructor is not (on the default policy
about 0.7x a bare predict, ``benchmarks/speed.py``). The prior carries **the fill, never the
decision**: at every step the mask is recomputed from that frame's own tapped pass, exactly as
without the prior, and only the rebuilt pixels may come from the previous reconstruction, when

* the stream's last reconstructed frame exists (same stream id, no ``reset()`` since),
* the new pixel mask lies inside that frame's pixel mask, and
* the frame's pixels under the new mask match that frame's raw pixels: mean absolute difference
  at most ``tol`` (uint8 levels, over the masked pixels and channels) - the erased object has
  not moved and nothing (the arm) has passed in front of it.

Otherwise the reconstructor runs as usual and its output becomes the stream's new reference. A
reused fill is compared with the frame that was actually rebuilt (the reference is not advanced
on reuse), so slow drift cannot accumulate past ``tol``. What a frame would be erased to is then
what the reconstructor gave for the same pixels under a same-or-larger mask one or more steps
before; a frame with nothing to erase clears its stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class _Ref:
    """One stream's last reconstructed frame: raw (H, W, 3) uint8, pix (H, W) bool (1 = rebuilt),
    purified (H, W, 3) uint8; and, for the usual next frame (the same mask), the flat indices of
    ``pix`` with the raw (int16) and rebuilt pixels there, so a reuse gathers only those."""

    raw: np.ndarray
    pix: np.ndarray
    purified: np.ndarray

    def __post_init__(self) -> None:
        self.idx = np.flatnonzero(self.pix)  # (k,) flat pixel indices, 1 = rebuilt
        self.raw_at = self.raw.reshape(-1, 3)[self.idx].astype(np.int16)  # (k, 3)
        self.fill_at = self.purified.reshape(-1, 3)[self.idx]  # (k, 3) uint8

    def under(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(indices, raw int16, fill) under `mask` (H, W) bool, or None when `mask` is empty or
        leaves this reference's mask."""
        if np.array_equal(mask, self.pix):
            return self.idx, self.raw_at, self.fill_at
        if not mask.any() or (mask & ~self.pix).any():
            return None
        idx = np.flatnonzero(mask)
        return idx, self.raw.reshape(-1, 3)[idx].astype(np.int16), self.purified.reshape(-1, 3)[idx]


class FillPrior:
    """Per-stream store of the last reconstruction, and the test that lets a frame reuse it.

    Args:
        tol: the largest mean absolute pixel difference (uint8 levels) under the new mask between
            the frame and the stream's reference frame for the fill to be reused.
    """

    def __init__(self, tol: float = 2.0):
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not math.isfinite(tol) or tol < 0:
            raise ValueError(f"temporal_tol must be a finite number >= 0 (uint8 levels), got {tol!r}")
        self.tol = float(tol)
        self._refs: dict = {}

    def reset(self) -> None:
        self._refs.clear()

    def forget(self, streams) -> None:
        """Clear the given streams' references (their frames had nothing erased)."""
        for s in streams:
            self._refs.pop(s, None)

    def __len__(self) -> int:
        return len(self._refs)

    def reuse(self, streams, images: np.ndarray, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which frames may take their fill from their stream's reference, and the filled frames.

        Args:
            streams: N stream ids (None: no stream, never reused).
            images: (N, H, W, 3) uint8 raw frames; pix: (N, H, W) bool, 1 = to be erased.

        Returns:
            reused (N,) bool; out (N, H, W, 3) uint8: the reused frames with the reference's pixels
            under `pix`, the others unchanged copies.
        """
        n = len(images)
        reused = np.zeros(n, bool)
        out = images.copy()
        for i, s in enumerate(streams):
            ref = self._refs.get(s) if s is not None else None
            got = None if ref is None or ref.raw.shape != images[i].shape else ref.under(pix[i])
            if got is None:
                continue
            idx, raw, fill = got
            diff = np.abs(images[i].reshape(-1, 3)[idx].astype(np.int16) - raw).mean()
            if diff <= self.tol:
                reused[i] = True
                out[i].reshape(-1, 3)[idx] = fill
        return reused, out

    def update(self, streams, images: np.ndarray, pix: np.ndarray, purified: np.ndarray, reused: np.ndarray,
               ok: np.ndarray) -> None:
        """After a chunk: a frame rebuilt afresh becomes its stream's reference; a frame with nothing
        erased clears its stream; a reused frame keeps the reference it was compared with; a frame
        that fell back clears its stream (nothing about it is trusted).

        Shapes: images, purified (N, H, W, 3) uint8; pix (N, H, W) bool; reused, ok (N,) bool."""
        for i, s in enumerate(streams):
            if s is None:
                continue
            if not ok[i] or not pix[i].any():
                self._refs.pop(s, None)
            elif not reused[i]:
                self._refs[s] = _Ref(images[i].copy(), pix[i].copy(), purified[i].copy())


def check_streams(streams, n: int) -> list:
    """`streams`: None (no temporal state) or N hashable ids, one per frame, all distinct."""
    if streams is None:
        return [None] * n
    if isinstance(streams, (str, bytes)) or not hasattr(streams, "__len__"):
        raise TypeError(f"streams must be a sequence of {n} ids (one per frame), got {type(streams).__name__}")
    streams = list(streams)
    if len(streams) != n:
        raise ValueError(f"streams has {len(streams)} ids for {n} frames")
    try:
        distinct = len(set(streams)) == n
    except TypeError as err:
        raise TypeError(f"stream ids must be hashable: {err}") from None
    if not distinct:
        raise ValueError("streams must be distinct: two frames of one batch cannot belong to the same stream")
    return streams
