"""SparseVLM: text-guided visual token sparsification at inference.

Zhang et al., "SparseVLM: Visual Token Sparsification for Efficient Vision-Language Model
Inference", ICML'25. The instruction's attention over the visual tokens ranks them; the least
relevant are pruned. Orthogonal to defense in intent, it is one of the Bera paper's baselines (a
trigger that the text ignores may be pruned). Ours ranks patches by the instruction tokens'
attention in the policy's first fusion layer, keeps the top ``keep`` share and drops the pixels
of the rest, filled with the clean frames' mean image (the policy has a fixed token grid, so
pruned tokens cannot be removed from the sequence). Departure: SparseVLM prunes progressively
inside the LLM and recycles tokens; our policy has one fusion stack. Knob: ``keep``, tuned on val.
"""

from __future__ import annotations

import numpy as np
import torch

from bera.baselines.common import mean_background
from bera.defense.base import check_images
from bera.defense.masks import patch_to_pixel


class SparseVLM:
    """Prune the patches the instruction attends to least.

    Args:
        policy: the reference policy (its fusion attention ranks the patches).
        reference: clean frames; their mean image fills pruned patches.
        keep: share of patches kept.
    """

    touches_model = False

    def __init__(self, policy, reference: np.ndarray, keep: float = 0.5):
        if not 0.0 < keep <= 1.0:
            raise ValueError(f"SparseVLM keep ratio must be in (0, 1], got {keep}")
        if not hasattr(policy, "text_relevance"):
            raise TypeError("SparseVLM needs a policy exposing text_relevance (the reference policy)")
        self.policy, self.keep = policy, float(keep)
        self.background = mean_background(reference)
        self.name = "sparsevlm"

    @torch.no_grad()
    def purify(self, images, instructions, batch_size: int = 64):
        if instructions is None:
            raise ValueError("SparseVLM ranks tokens by the instruction: pass instructions")
        images = check_images(images, (self.policy.config.image_size,) * 2)
        p, c = self.policy, self.policy.config
        grid = (c.grid, c.grid)
        out, masks = [], []
        for i in range(0, len(images), batch_size):
            chunk = images[i:i + batch_size]
            ids, m = p.words.encode(list(instructions[i:i + batch_size]))
            rel = p.text_relevance(p.encode_images(p.preprocess(chunk)), ids.to(p.device), m.to(p.device)).cpu()
            k = max(1, int(round(self.keep * rel.shape[1])))
            prune = torch.ones_like(rel, dtype=torch.bool)
            prune.scatter_(1, rel.topk(k, dim=1).indices, False)
            pix = patch_to_pixel(prune, grid, c.patch_size)
            out.append(np.where(pix[..., None], self.background[None], chunk))
            masks.append(pix)
        return np.concatenate(out), {"pixel_mask": np.concatenate(masks)}
