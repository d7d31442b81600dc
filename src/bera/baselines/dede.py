"""DeDe: random masking + decoder reconstruction, no detection.

Hou et al., "DeDe: Detecting Backdoor Samples for SSL Encoders via Decoders", CVPR'25. DeDe
trains a decoder on a self-supervised encoder and masks the input at random, so a trigger is
often hit and its mapping broken. Ours masks a random share of the patches of every frame and
rebuilds them with the *same* MAE-style reconstructor Bera uses (the fairest comparison: the
only difference is where the mask goes). Departure: DeDe's decoder is trained on a separate
dataset; ours on the clean downstream frames, like Bera's. Knob: the mask ratio, tuned on val.
"""

from __future__ import annotations

import numpy as np
import torch

from bera.baselines.common import inpaint
from bera.defense.adapters import make_tap
from bera.defense.base import check_images


class DeDe:
    """Random patch masking + reconstruction.

    Args:
        policy: the policy whose frozen encoder gives the global embedding e.
        reconstructor: the trained reconstructor.
        ratio: share of patches masked per frame.
        seed: seeds the masks (each call draws fresh masks from one generator).
    """

    touches_model = False

    def __init__(self, policy, reconstructor, ratio: float = 0.25, seed: int = 0):
        if not 0.0 < ratio < 1.0:
            raise ValueError(f"DeDe mask ratio must be in (0, 1), got {ratio}")
        self.policy, self.rec, self.ratio = policy, reconstructor, float(ratio)
        self.tap = make_tap(policy)
        self.gen = torch.Generator().manual_seed(seed)
        self.name = "dede"

    def purify(self, images, instructions=None, batch_size: int = 64):
        images = check_images(images, self.tap.image_size)
        m = self.tap.grid[0] * self.tap.grid[1]
        k = max(1, int(round(self.ratio * m)))
        out, masks = [], []
        for i in range(0, len(images), batch_size):
            chunk = images[i:i + batch_size]
            mask = torch.zeros(len(chunk), m, dtype=torch.bool)
            for j in range(len(chunk)):
                mask[j, torch.randperm(m, generator=self.gen)[:k]] = True
            rec, pix = inpaint(self.policy, self.tap, self.rec, chunk, mask)
            out.append(rec)
            masks.append(pix)
        return np.concatenate(out), {"pixel_mask": np.concatenate(masks)}
