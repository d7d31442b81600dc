"""SampDetox: two-stage stochastic corruption and diffusion denoising.

Yang et al., "SampDetox: Black-box Backdoor Defense via Perturbation-based Sample
Detoxification", NeurIPS'24. Stage 1 adds weak noise everywhere and denoises (removes
low-visibility triggers); stage 2 finds the regions that stage 1 left visibly different
(structural dissimilarity between the input and the stage-1 output, where a high-visibility
trigger survives), corrupts them with strong noise and denoises them again.

Ours: stage 1 = DDIM restoration from step ``t_weak``; a local SSIM map (7 x 7 windows) between
input and stage-1 output; pixels whose SSIM falls below ``ssim_floor`` (grown by 4 px) are
regenerated from step ``t_strong`` while the rest of the frame stays pinned to the stage-1
output. Departure: the diffusion model is the small local one (see ZIP). Knobs: ``t_weak``,
``t_strong``, ``ssim_floor``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from bera.defense.base import check_images
from bera.defense.erase import to_pixels, to_uint8


def local_ssim(a: torch.Tensor, b: torch.Tensor, window: int = 7) -> torch.Tensor:
    """Per-pixel SSIM of two (N, 3, H, W) images in [-1, 1], channel mean -> (N, 1, H, W)."""
    a, b = (a + 1) / 2, (b + 1) / 2
    pad = window // 2
    mu_a = F.avg_pool2d(a, window, 1, pad, count_include_pad=False)
    mu_b = F.avg_pool2d(b, window, 1, pad, count_include_pad=False)
    va = F.avg_pool2d(a * a, window, 1, pad, count_include_pad=False) - mu_a ** 2
    vb = F.avg_pool2d(b * b, window, 1, pad, count_include_pad=False) - mu_b ** 2
    cov = F.avg_pool2d(a * b, window, 1, pad, count_include_pad=False) - mu_a * mu_b
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (va + vb + c2))
    return s.mean(1, keepdim=True)


class SampDetox:
    """Weak global + strong local diffusion corruption and denoising.

    Args:
        diffusion: a trained :class:`bera.baselines.diffusion.Diffusion`.
        t_weak, t_strong: noise steps of the two stages.
        ssim_floor: pixels whose local SSIM (input vs stage 1) is below it are regenerated.
        n_steps: DDIM steps per stage.
        seed: seeds the noise.
    """

    touches_model = False

    def __init__(self, diffusion, t_weak: int = 100, t_strong: int = 500, ssim_floor: float = 0.5, n_steps: int = 8,
                 seed: int = 0):
        if not 0 < t_weak < t_strong:
            raise ValueError(f"need 0 < t_weak < t_strong, got {t_weak}, {t_strong}")
        if not 0.0 < ssim_floor < 1.0:
            raise ValueError(f"ssim_floor must be in (0, 1), got {ssim_floor}")
        self.diffusion, self.t_weak, self.t_strong = diffusion, int(t_weak), int(t_strong)
        self.ssim_floor, self.n_steps = float(ssim_floor), int(n_steps)
        self.gen = torch.Generator().manual_seed(seed)
        self.name = "sampdetox"

    @torch.no_grad()
    def purify(self, images, instructions=None, batch_size: int = 32):
        images = check_images(images)
        out, masks = [], []
        dev = next(self.diffusion.parameters()).device
        for i in range(0, len(images), batch_size):
            x = to_pixels(images[i:i + batch_size], dev)
            s1 = self.diffusion.restore(x, self.t_weak, self.n_steps, self.gen)
            visible = (local_ssim(x, s1) < self.ssim_floor).float()
            visible = F.max_pool2d(visible, 9, 1, 4)
            s2 = s1
            if visible.any():
                s2 = self.diffusion.restore(s1, self.t_strong, self.n_steps, self.gen, known=s1, mask=visible)
            out.append(to_uint8(s2))
            masks.append(visible[:, 0].bool().cpu().numpy())
        return np.concatenate(out), {"pixel_mask": np.concatenate(masks)}
