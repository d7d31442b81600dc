"""The one interface every input defense shares, Bera and the baselines alike.

A defense sees the images and instructions a policy is about to get and returns the images the
policy should get instead, plus per-image information:

    purified, info = defense.purify(images, instructions)

``images``: (N, H, W, 3) uint8; ``purified``: the same shape and dtype; ``info``: a dict of
arrays or lists with N entries each (what was flagged, scores, masks, ...). Defenses that must
also change the model (trigger-inversion baselines) say so in their ``touches_model`` flag.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Defense(Protocol):
    name: str
    touches_model: bool

    def purify(self, images: np.ndarray, instructions: list[str]) -> tuple[np.ndarray, dict]:
        ...


class NoDefense:
    """The identity: the "No Defense" row of the paper's tables."""

    name = "none"
    touches_model = False

    def purify(self, images: np.ndarray, instructions: list[str]) -> tuple[np.ndarray, dict]:
        return images, {}


def check_images(images, size: tuple[int, int] | None = None) -> np.ndarray:
    """Validate a batch for a defense and return it as (N, H, W, 3) uint8.

    Accepted: uint8 in [0, 255], or floats in [0, 1] (converted exactly by rounding x * 255).
    Refused with a ``ValueError`` naming the problem: wrong rank or channel count, another
    dtype, floats outside [0, 1], NaN or Inf, an empty batch, or (with `size`) another size.
    """
    arr = np.asarray(images)
    if arr.ndim != 4:
        raise ValueError(f"images must have rank 4 (N, H, W, 3), got rank {arr.ndim} with shape {arr.shape}")
    if arr.shape[-1] != 3:
        raise ValueError(f"images must have 3 channels (RGB, last axis), got {arr.shape[-1]}")
    if arr.shape[0] == 0:
        raise ValueError("empty batch")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise ValueError("images contain NaN or Inf")
        lo, hi = float(arr.min()), float(arr.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"float images must lie in [0, 1], got values in [{lo:.3g}, {hi:.3g}]")
        arr = np.round(arr * 255.0).astype(np.uint8)
    elif arr.dtype != np.uint8:
        raise ValueError(f"images must be uint8 or float in [0, 1], got dtype {arr.dtype}")
    if size is not None and tuple(arr.shape[1:3]) != tuple(size):
        raise ValueError(f"images must be {size[0]}x{size[1]} (the vision tower's patch grid), got "
                         f"{arr.shape[1]}x{arr.shape[2]}")
    return arr
