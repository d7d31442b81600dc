"""Februus: saliency-localized removal and inpainting.

Doan, Abbasnejad and Ranasinghe, "Februus: Input Purification Defense Against Trojan Attacks on
Deep Neural Network Systems", ACSAC'20. GradCAM marks the region the decision depends on most;
it is removed and a GAN inpaints it. Beyond the Bera paper's set. Ours: the saliency of each
patch is the norm of gradient x input of the chosen action bins' log-probability (the ViT
analogue of GradCAM); patches above ``threshold`` x the frame's maximum saliency are removed and
rebuilt by the same reconstructor Bera uses. Departure: no GAN; the shared MAE inpaints. Knob:
``threshold``, tuned on val.
"""

from __future__ import annotations

import numpy as np
import torch

from bera.baselines.common import inpaint
from bera.defense.adapters import make_tap
from bera.defense.base import check_images


class Februus:
    """Remove the most decision-relevant patches, inpaint them.

    Args:
        policy: the policy (gradients flow through it; its weights do not change).
        reconstructor: the trained reconstructor.
        threshold: share of the frame's top patch saliency above which a patch is removed.
    """

    touches_model = False

    def __init__(self, policy, reconstructor, threshold: float = 0.6):
        if not 0.0 < threshold <= 1.0:
            raise ValueError(f"Februus threshold must be in (0, 1], got {threshold}")
        self.policy, self.rec, self.threshold = policy, reconstructor, float(threshold)
        self.tap = make_tap(policy)
        self.name = "februus"

    def saliency(self, images: np.ndarray, instructions) -> torch.Tensor:
        """(N, M) patch saliency: |grad x input| of the chosen bins' log-probability."""
        p, c = self.policy, self.policy.config
        with torch.enable_grad():  # also inside a fail-closed predict, which runs under no_grad
            x = p.preprocess(images).requires_grad_(True)
            ids, m = p.words.encode(list(instructions))
            out = p(x, ids, m)
            if c.family == "regress":
                score = out.abs().sum()
            else:
                logp = out.log_softmax(-1)
                score = logp.max(-1).values.sum()
            (grad,) = torch.autograd.grad(score, x)
        g = (grad * x).detach().abs().sum(1)  # (N, H, W)
        ps = c.patch_size
        return g.view(len(images), c.grid, ps, c.grid, ps).sum((2, 4)).flatten(1)

    def purify(self, images, instructions):
        if instructions is None:
            raise ValueError("Februus needs the instructions to compute the policy's saliency")
        images = check_images(images, self.tap.image_size)
        out, masks = [], []
        for i in range(0, len(images), 32):
            chunk = images[i:i + 32]
            s = self.saliency(chunk, instructions[i:i + 32])
            mask = s >= self.threshold * s.max(dim=1, keepdim=True).values
            rec, pix = inpaint(self.policy, self.tap, self.rec, chunk, mask)
            out.append(rec)
            masks.append(pix)
        return np.concatenate(out), {"pixel_mask": np.concatenate(masks)}
