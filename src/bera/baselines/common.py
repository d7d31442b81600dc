"""Pieces several baselines share: a neutral background to fill removed patches with, and the
MAE reconstructor call used by the inpainting baselines."""

from __future__ import annotations

import numpy as np
import torch

from bera.defense.adapters import FINAL
from bera.defense.base import check_images
from bera.defense.masks import patch_to_pixel
from bera.defense.erase import to_pixels, to_uint8


def mean_background(reference: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 per-pixel mean of clean reference frames: what an empty scene looks like."""
    ref = check_images(reference)
    return np.round(ref.astype(np.float64).mean(0)).astype(np.uint8)


@torch.no_grad()
def inpaint(policy, tap, reconstructor, images: np.ndarray, mask: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Rebuild the masked patches with the reconstructor. mask: (N, M), 1 = remove.

    Returns (images with masked patches rebuilt, pixel mask (N, H, W))."""
    pix = patch_to_pixel(mask, tap.grid, tap.patch_size)
    if not mask.any():
        return images.copy(), pix
    dev = next(reconstructor.parameters()).device
    e = tap.run(policy.preprocess(images), (FINAL,)).pooled
    rec = to_uint8(reconstructor.erase(to_pixels(images, dev), e.to(dev), mask.to(dev)))
    return np.where(pix[..., None], rec, images), pix
