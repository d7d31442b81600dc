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


def check_images(images) -> np.ndarray:
    """Validate a batch for a defense: (N, H, W, 3) uint8, N >= 1. Returns it as an array."""
    arr = np.asarray(images)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ValueError(f"images must be (N, H, W, 3), got shape {arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"images must be uint8, got {arr.dtype}")
    if arr.shape[0] == 0:
        raise ValueError("empty batch")
    return arr
