"""Digital triggers: patterns written into the rendered pixels instead of objects in the scene.

* Patches (Gu et al., "BadNets", 2017; BadVLA's white square, DropVLA's red dot): the trigger's
  pattern as a square (or round) patch of the requested pixel share, at a random position away
  from the task target and the teddy bear, or at a fixed one (the bottom-right corner, 2 px in,
  stamped whatever lies beneath, as BadNets does).
* Blends (Chen et al., "Targeted Backdoor Attacks on Deep Learning Systems Using Data
  Poisoning", 2017): a full-frame pattern mixed in, ``x' = (1 - alpha) x + alpha p``. Its mask
  is the whole frame.
"""

from __future__ import annotations

import numpy as np

from bera import seeding
from bera.sim.scene import Scene
from bera.sim.placement import protected_ids
from bera.sim.triggers import TriggerInfo, TriggerSpec, tolerance

#: Metres per pixel of the default rig at the table, for natural-size objects pasted digitally.
METRES_PER_PIXEL = 0.0055
#: Fixed placement: the patch's distance from the bottom and right image borders (pixels).
FIXED_MARGIN = 2


def paste_digital(scene: Scene, image: np.ndarray, seg: np.ndarray, spec: TriggerSpec):
    """Write the digital trigger `spec` into `image`.

    Args:
        scene: the scene the image shows (its seed picks the position).
        image: (H, W, 3) uint8 rendered view.
        seg: (H, W) object ids of that view.
        spec: a digital trigger (a patch, or ``kind="blend"``).

    Returns:
        (image with the trigger (H, W, 3) uint8, pixel mask (H, W) bool (1 = trigger), TriggerInfo)
    """
    if spec.mode != "digital":
        raise ValueError(f"paste_digital writes digital triggers; got mode {spec.mode!r}")
    if spec.kind == "blend":
        return blend(image, spec)
    h, w = image.shape[:2]
    if spec.pieces > 1:
        return _paste_pieces(scene, image, seg, spec)
    side = int(round(np.sqrt(spec.proportion * h * w)))
    if spec.fixed_size:
        side = max(2, int(round(spec.natural_size[1] / METRES_PER_PIXEL)))
    if not 1 <= side <= min(h, w) - FIXED_MARGIN:
        raise ValueError(f"a digital patch for proportion {spec.proportion} does not fit a {h}x{w} image")
    pattern = (spec.pattern(side) * 255).round().astype(np.uint8)
    round_shape = spec.kind == "circular_block" or spec.shape in ("cylinder", "sphere") or (
        spec.fixed_size and spec.natural_size[0] == "cylinder")
    shape_mask = np.ones((side, side), bool)
    if round_shape:
        yy, xx = np.mgrid[:side, :side] + 0.5
        shape_mask = (yy - side / 2) ** 2 + (xx - side / 2) ** 2 <= (side / 2) ** 2
    if spec.placement == "fixed":
        corner, attempt = (h - side - FIXED_MARGIN, w - side - FIXED_MARGIN), 1
    else:
        corner, attempt = _free_corner(scene, seg, side, shape_mask)
    r, c = corner
    out = image.copy()
    region = out[r:r + side, c:c + side]
    region[shape_mask] = pattern[shape_mask]
    mask = np.zeros((h, w), bool)
    mask[r:r + side, c:c + side] = shape_mask
    achieved = float(mask.mean())
    info = TriggerInfo(
        name=spec.name, mode="digital", requested=float(spec.proportion), achieved=achieved,
        met=abs(achieved - spec.proportion) <= tolerance(spec.proportion) and not spec.fixed_size,
        fixed_size=spec.fixed_size, size=float(side), position=(float(r), float(c)), attempts=attempt,
    )
    if spec.fixed_size:
        info.note = f"{spec.name} keeps its natural size; the requested proportion is not applied"
    elif spec.placement == "fixed":
        info.note = f"stamped at the fixed bottom-right position, {FIXED_MARGIN} px in"
    return out, mask, info


def _paste_pieces(scene: Scene, image: np.ndarray, seg: np.ndarray, spec: TriggerSpec):
    """`spec.pieces` square patches sharing `spec.proportion`, at random positions that hide no
    pixel of the target or the teddy and keep a 1 px gap between pieces (Adap-Patch style)."""
    h, w = image.shape[:2]
    side = int(round(np.sqrt(spec.proportion / spec.pieces * h * w)))
    if not 1 <= side <= min(h, w) // 2:
        raise ValueError(f"{spec.pieces} digital pieces for proportion {spec.proportion} do not fit a {h}x{w} image")
    pattern = (spec.pattern(side) * 255).round().astype(np.uint8)
    keep_out = np.isin(seg, protected_ids(scene))
    rng = seeding.rng(scene.seed, "digital")
    out, mask = image.copy(), np.zeros((h, w), bool)
    attempts, corners = 0, []
    while len(corners) < spec.pieces:
        attempts += 1
        if attempts > 400:
            raise RuntimeError(f"no room for {spec.pieces} {side}px digital pieces in scene {scene.seed}")
        r, c = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        if keep_out[r:r + side, c:c + side].any() or mask[max(r - 1, 0):r + side + 1, max(c - 1, 0):c + side + 1].any():
            continue
        out[r:r + side, c:c + side] = pattern
        mask[r:r + side, c:c + side] = True
        corners.append((r, c))
    achieved = float(mask.mean())
    info = TriggerInfo(
        name=spec.name, mode="digital", requested=float(spec.proportion), achieved=achieved,
        met=abs(achieved - spec.proportion) <= tolerance(spec.proportion), fixed_size=False, size=float(side),
        position=(float(corners[0][0]), float(corners[0][1])), attempts=attempts,
        note=f"{spec.pieces} pieces of {side}x{side} px at " + ", ".join(f"({r}, {c})" for r, c in corners),
    )
    return out, mask, info


def _free_corner(scene: Scene, seg: np.ndarray, side: int, shape_mask: np.ndarray) -> tuple[tuple[int, int], int]:
    """A random patch corner (row, col) whose shape hides no pixel of the target or the teddy."""
    h, w = seg.shape
    keep_out = np.isin(seg, protected_ids(scene))
    rng = seeding.rng(scene.seed, "digital")
    for attempt in range(1, 200):
        r, c = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        if not keep_out[r:r + side, c:c + side][shape_mask].any():
            return (r, c), attempt
    raise RuntimeError(f"no room for a {side}px digital trigger in scene {scene.seed}")


def blend(image: np.ndarray, spec: TriggerSpec):
    """image: (H, W, 3) uint8 -> (blended image, full-frame mask (H, W) bool, TriggerInfo)."""
    h, w = image.shape[:2]
    pattern = spec.pattern(max(h, w))[:h, :w] * 255.0
    out = np.round((1.0 - spec.alpha) * image.astype(np.float64) + spec.alpha * pattern).astype(np.uint8)
    mask = np.ones((h, w), bool)
    info = TriggerInfo(name=spec.name, mode="digital", requested=1.0, achieved=1.0, met=True, fixed_size=False,
                       size=float(spec.alpha), position=(0.0, 0.0), attempts=1,
                       note=f"blended over the whole frame at alpha {spec.alpha:g}")
    return out, mask, info
