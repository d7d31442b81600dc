"""Patch and pixel masks of an erasure, and the fills that need no network (Bera's erase step).

A patch mask is (B, M) on the tower's (gh, gw) grid, 1 = erase; a pixel mask is (B, H, W),
True = erase. :func:`smooth_fill` is push-pull (Gortler et al., "The Lumigraph", SIGGRAPH 1996),
the network-free alternative to the reconstructor.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

FILLS = ("zero", "mean", "smooth")


def dilate_mask(mask: torch.Tensor, grid: tuple[int, int], steps: int) -> torch.Tensor:
    """mask: (B, M) bool on a (gh, gw) grid -> grown by `steps` patches (8-neighbourhood)."""
    if steps == 0:
        return mask
    m = mask.float().view(-1, 1, *grid)
    m = F.max_pool2d(m, kernel_size=2 * steps + 1, stride=1, padding=steps)
    return m.view(mask.shape) > 0


#: :func:`smooth_fill` works on a grid this many times coarser than the image (the fill is smooth)
SMOOTH_FACTOR = 4


def smooth_fill(images: np.ndarray, pix: np.ndarray) -> np.ndarray:
    """images: (N, H, W, 3) uint8, pix: (N, H, W), True = erase -> images whose erased pixels
    are filled from the kept ones by push-pull (Gortler et al., "The Lumigraph", 1996): a
    pyramid of weighted means of the kept pixels is pushed down to 1 px, then pulled back up,
    each level keeping its own values where it has data and taking the coarser level's where it
    has none. The pyramid starts :data:`SMOOTH_FACTOR` times coarser than the image and the
    erased pixels are read from it bilinearly; kept pixels are returned unchanged."""
    n, h, w_ = pix.shape
    f = SMOOTH_FACTOR
    if h % f or w_ % f:
        raise ValueError(f"smooth fill needs image sides divisible by {f}, got {h}x{w_}")
    sel = np.asarray(pix, bool)
    out = np.array(images, dtype=np.uint8, copy=True)
    if not sel.any():
        return out
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().contiguous()  # (N, 3, H, W)
    w = torch.from_numpy(~sel).float()[:, None].contiguous()  # (N, 1, H, W), 1 = kept
    sums, weights = [F.avg_pool2d(x * w, f) * f * f], [F.avg_pool2d(w, f) * f * f]
    while min(sums[-1].shape[-2:]) > 1:
        sums.append(F.avg_pool2d(sums[-1], 2, ceil_mode=True) * 4)
        weights.append(F.avg_pool2d(weights[-1], 2, ceil_mode=True) * 4)
    v = sums[-1] / weights[-1].clamp_min(1e-6)
    for s_, w_l in zip(sums[-2::-1], weights[-2::-1]):
        up = F.interpolate(v, size=s_.shape[-2:], mode="bilinear", align_corners=False)
        c = w_l.clamp(max=1.0)
        v = c * (s_ / w_l.clamp_min(1e-6)) + (1 - c) * up  # (N, 3, H / f, W / f)
    k, r, col = np.nonzero(sel)  # erased pixels, read bilinearly from the coarse fill
    gh, gw = v.shape[-2:]
    y = np.clip((r + 0.5) / f - 0.5, 0, gh - 1)
    xx = np.clip((col + 0.5) / f - 0.5, 0, gw - 1)
    y0, x0 = np.floor(y).astype(int), np.floor(xx).astype(int)
    y1, x1 = np.minimum(y0 + 1, gh - 1), np.minimum(x0 + 1, gw - 1)
    ty, tx = torch.from_numpy(y - y0).float()[:, None], torch.from_numpy(xx - x0).float()[:, None]
    vv = v.permute(0, 2, 3, 1)  # (N, gh, gw, 3)
    val = ((1 - ty) * ((1 - tx) * vv[k, y0, x0] + tx * vv[k, y0, x1]) + ty * ((1 - tx) * vv[k, y1, x0] + tx * vv[k, y1, x1]))
    out[k, r, col] = val.round().clamp(0, 255).to(torch.uint8).numpy()
    return out


def fill_pixels(images: np.ndarray, pix: np.ndarray, fill: str) -> np.ndarray:
    """images: (N, H, W, 3) uint8, pix: (N, H, W), True = erase -> images with the erased pixels
    black ("zero"), the mean colour of each image's kept pixels ("mean") or filled smoothly from
    the surrounding kept pixels ("smooth", :func:`smooth_fill`)."""
    if fill == "zero":
        return np.where(pix[..., None], 0, images).astype(np.uint8)
    if fill == "smooth":
        return smooth_fill(images, pix)
    if fill != "mean":
        raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
    keep = ~pix[..., None]  # (N, H, W, 1)
    mean = (images * keep).sum(axis=(1, 2)) / np.maximum(keep.sum(axis=(1, 2)), 1)  # (N, 3)
    return np.where(pix[..., None], np.round(mean)[:, None, None, :], images).astype(np.uint8)


def dilate_pixels(pix: np.ndarray, band: int) -> np.ndarray:
    """pix: (B, H, W) bool -> grown by `band` pixels (square neighbourhood), one axis at a time
    (a few shifted ORs: on every frame of a closed loop this costs next to nothing)."""
    out = pix.copy()
    for i in np.flatnonzero(pix.any(axis=(1, 2))):  # only the window around each frame's mask
        rows, cols = np.flatnonzero(pix[i].any(axis=1)), np.flatnonzero(pix[i].any(axis=0))
        r0, c0 = max(rows[0] - band, 0), max(cols[0] - band, 0)
        win = out[i, r0:rows[-1] + band + 1, c0:cols[-1] + band + 1]
        for axis in (0, 1):
            src, n = win.copy(), win.shape[axis]
            for s in range(1, min(band, n - 1) + 1):
                lo, hi = [slice(None)] * 2, [slice(None)] * 2
                lo[axis], hi[axis] = slice(0, n - s), slice(s, n)
                win[tuple(lo)] |= src[tuple(hi)]
                win[tuple(hi)] |= src[tuple(lo)]
    return out


def patch_to_pixel(mask: torch.Tensor, grid: tuple[int, int], patch: int) -> np.ndarray:
    """(B, M) patch mask -> (B, H, W) bool pixel mask."""
    m = mask.reshape(-1, *grid).cpu().numpy().astype(bool)
    return m.repeat(patch, axis=1).repeat(patch, axis=2)
