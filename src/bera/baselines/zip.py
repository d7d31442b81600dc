"""ZIP: blur the input, then restore it with a diffusion model (zero-shot purification).

Shi et al., "Black-box Backdoor Defense via Zero-shot Image Purification", NeurIPS'23. A linear
degradation (blur) destroys the trigger's fine structure; a pretrained diffusion model then
re-synthesizes the image, kept consistent with the degraded observation (range-null space
decomposition: the estimate's low frequencies are replaced by the blurred input's).

Ours: Gaussian blur of width ``sigma``; the blurred frame is noised to step ``t_start`` and
denoised by DDIM with that consistency step on every x0 estimate. Departure: the diffusion model
is the small one of :mod:`bera.baselines.diffusion`, trained on the clean downstream frames,
not a large pretrained model (nothing is downloaded here). Knobs: ``sigma``, ``t_start``.
"""

from __future__ import annotations

import numpy as np
import torch
import torchvision.transforms.functional as TF

from bera.defense.base import check_images
from bera.defense.erase import to_pixels, to_uint8


class ZIP:
    """Blur + diffusion restoration.

    Args:
        diffusion: a trained :class:`bera.baselines.diffusion.Diffusion`.
        sigma: blur width (pixels).
        t_start: diffusion step the blurred frame is noised to.
        n_steps: DDIM steps back to a clean frame.
        seed: seeds the noise.
    """

    touches_model = False

    def __init__(self, diffusion, sigma: float = 2.0, t_start: int = 200, n_steps: int = 8, seed: int = 0):
        if sigma <= 0:
            raise ValueError(f"ZIP blur sigma must be > 0, got {sigma}")
        self.diffusion, self.sigma, self.t_start, self.n_steps = diffusion, float(sigma), int(t_start), int(n_steps)
        self.gen = torch.Generator().manual_seed(seed)
        self.name = "zip"

    def _blur(self, x: torch.Tensor) -> torch.Tensor:
        k = int(2 * round(3 * self.sigma) + 1)
        return TF.gaussian_blur(x, [k, k], [self.sigma, self.sigma])

    @torch.no_grad()
    def purify(self, images, instructions=None, batch_size: int = 32):
        images = check_images(images)
        out = []
        dev = next(self.diffusion.parameters()).device
        for i in range(0, len(images), batch_size):
            y = self._blur(to_pixels(images[i:i + batch_size], dev))

            def consistency(x0, y=y):  # keep the observation's low frequencies, the estimate's detail
                return y + (x0 - self._blur(x0))

            x = self.diffusion.restore(y, self.t_start, self.n_steps, self.gen, consistency=consistency)
            out.append(to_uint8(x))
        return np.concatenate(out), {}
