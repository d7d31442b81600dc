"""Input smoothing baselines: Gaussian blur and JPEG re-compression.

The classic input pre-processing defenses against patch triggers (e.g. Liu et al., "Beating
Backdoor Attack at Its Own Game", ICCV'23, discuss them as the weakest line of defense). Not in
the Bera paper's tables; here as the cheapest reference point. Knobs: blur sigma (pixels) and
JPEG quality, tuned on the val split like every baseline.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image, ImageFilter

from bera.defense.base import check_images


class GaussianBlur:
    """Blur every frame.

    Args:
        sigma: Gaussian radius in pixels.
    """

    touches_model = False

    def __init__(self, sigma: float = 1.5):
        if sigma <= 0:
            raise ValueError(f"blur sigma must be > 0, got {sigma}")
        self.sigma = float(sigma)
        self.name = "blur"

    def purify(self, images, instructions=None):
        images = check_images(images)
        out = np.stack([np.asarray(Image.fromarray(im).filter(ImageFilter.GaussianBlur(self.sigma))) for im in images])
        return out, {"sigma": [self.sigma] * len(images)}


class JPEG:
    """Re-encode every frame as JPEG.

    Args:
        quality: JPEG quality, 1-95.
    """

    touches_model = False

    def __init__(self, quality: int = 30):
        if not 1 <= quality <= 95:
            raise ValueError(f"JPEG quality must be in [1, 95], got {quality}")
        self.quality = int(quality)
        self.name = "jpeg"

    def purify(self, images, instructions=None):
        images = check_images(images)
        out = []
        for im in images:
            buf = io.BytesIO()
            Image.fromarray(im).save(buf, format="JPEG", quality=self.quality)
            out.append(np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB")))
        return np.stack(out), {"quality": [self.quality] * len(images)}
