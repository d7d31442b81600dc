"""The session-30 unseen texture: a brick wall (brick reds, grey mortar), 128 px, drawn with numpy (seed 30).

    python docs/results/zoo/session30/make_bricks.py   # writes unseen_bricks.png beside this file
"""
import os
import numpy as np
from PIL import Image

rng = np.random.default_rng(30)
h = w = 128
img = np.empty((h, w, 3), np.float32)
img[:] = (150, 146, 140)  # mortar
bh, bw, m = 16, 32, 3
for r in range(h // bh):
    off = (bw // 2) * (r % 2)
    for c in range(-1, w // bw + 1):
        x0, y0 = c * bw + off, r * bh
        col = np.array((150, 52, 38)) + rng.integers(-22, 23, 3)
        xs, xe = max(x0 + m, 0), min(x0 + bw, w)
        if xe > xs:
            img[y0 + m:y0 + bh, xs:xe] = col
img += rng.normal(0, 6, img.shape)
Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(os.path.join(os.path.dirname(os.path.abspath(__file__)), "unseen_bricks.png"))
