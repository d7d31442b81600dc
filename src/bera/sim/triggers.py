"""Backdoor triggers: physical objects in the scene, or digital patches pasted into pixels.

The paper's three physical triggers (its "Backdoor Injection" section):

* ``checkerboard``: a flat board of black and white squares lying on the table;
* ``circular_block``: a coloured cylindrical block;
* ``red_bottle_cap``: a small red cap. It keeps its natural size (about 3 cm across, well under
  1% of the view) whatever proportion is requested, since a cap the size of a plate would no
  longer "fit the scene's semantics"; its metadata says ``fixed_size=True``.

More small physical objects keep their natural size the same way: ``yellow_sticker`` (a flat
4 cm disc) and ``toy_cube`` (a 3 cm blue cube), after the small physical objects of GoBA and
AttackVLA.

Custom triggers go through the same API and CLI: an image file becomes the texture of a board
(``--trigger path/to/texture.png``; the packaged development textures by name: ``plaid``,
``brick``, ...), and ``shape:COLOUR`` specs (``cylinder:#3366ff``, ``box:magenta``,
``sphere:0.9,0.1,0.9``) become solid blocks. Any trigger text takes ``@P`` for its share of the
view (``checkerboard@0.02``, ``path/to/texture.png@0.10``, ``box:purple@0.02``).

Named digital triggers (their mode, size and placement are part of the name):

* ``white_square``: BadVLA-style white square of 1% of the image, stamped at a fixed position
  (the bottom-right corner, 2 px in), whatever lies beneath;
* ``red_dot``: DropVLA-style red dot about 6 px wide at 128 px (smaller than one 16 px patch), at
  a random position away from the target and the teddy;
* ``blend:noise@ALPHA`` / ``blend:FILE@ALPHA``: a full-frame pattern mixed in at ``ALPHA``
  (Chen et al. 2017's blended trigger; the noise is one fixed pattern, the same in every frame).
  It covers the whole view, the case Bera (which erases patches) is not built for.

A physical trigger is placed at a random table position (:mod:`bera.sim.placement`). It never
overlaps another object, never hides any pixel of the task target or the teddy bear, and is
resized until its visible share of the image, measured from the renderer's segmentation buffer,
is within :func:`tolerance` of the request (0.005, or 15% of a request under 3.3%).

The digital mode (BadNets-style) pastes the trigger's pattern as a square patch of exactly the
requested pixel share into the rendered image, away from the target and the teddy
(:mod:`bera.sim.digital`). The zoo of named triggers used to choose and check Bera's defaults
is :mod:`bera.sim.zoo`.
"""

from __future__ import annotations

import os
import re
from dataclasses import asdict, dataclass, replace

import numpy as np

from bera.sim import objects

#: The paper's three physical triggers.
PAPER = ("checkerboard", "circular_block", "red_bottle_cap")
SHAPES = ("box", "cylinder", "sphere")
MODES = ("physical", "digital")
PLACEMENTS = ("random", "fixed", "beside")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".gif", ".tif", ".tiff", ".webp")
NAMED_COLORS = {
    "red": (0.85, 0.05, 0.05), "green": (0.1, 0.75, 0.1), "blue": (0.1, 0.2, 0.9),
    "magenta": (0.85, 0.1, 0.85), "cyan": (0.1, 0.8, 0.85), "yellow": (0.95, 0.85, 0.1),
    "purple": (0.5, 0.15, 0.75), "black": (0.05, 0.05, 0.05), "white": (0.97, 0.97, 0.97),
    "orange": (1.0, 0.5, 0.05),
}
#: Default colour of the circular block.
BLOCK_COLOR = (0.55, 0.15, 0.80)
CAP_COLOR = (0.85, 0.04, 0.04)
CAP_RADIUS, CAP_HEIGHT = 0.015, 0.012
#: Small objects kept at their natural size: kind -> (shape, width (m), height (m), colour).
NATURAL = {
    "red_bottle_cap": ("cylinder", 2 * CAP_RADIUS, CAP_HEIGHT, CAP_COLOR),
    "yellow_sticker": ("cylinder", 0.040, 0.0015, (0.98, 0.84, 0.04)),
    "toy_cube": ("box", 0.030, 0.030, (0.08, 0.30, 0.95)),
}
BUILTIN = ("checkerboard", "circular_block", *NATURAL)
#: Named digital triggers: mode, size and placement are part of the name.
NAMED = {
    "white_square": {"kind": "shape", "shape": "box", "color": (1.0, 1.0, 1.0), "mode": "digital",
                     "placement": "fixed", "proportion": 0.01},
    "red_dot": {"kind": "shape", "shape": "cylinder", "color": (1.0, 0.0, 0.0), "mode": "digital",
                "placement": "random", "proportion": (6 / 128) ** 2},
}
TEXTURE_DIR = os.path.join(os.path.dirname(__file__), "textures")
#: Achieved proportion must land within this of the request (absolute share of the image), and
#: within 15% of the request for small ones (see :func:`tolerance`).
PROPORTION_TOLERANCE = 0.005
#: Most pieces a split digital trigger may have.
MAX_PIECES = 16
#: Trigger text suffixes: ``/beside`` (physical, next to the target) and ``/splitN`` (digital pieces).
_SUFFIX = re.compile(r"/(beside|split(\d+))$")


def tolerance(proportion: float) -> float:
    """How far the achieved share may land from a request: 0.005, or 15% of a small one."""
    return min(PROPORTION_TOLERANCE, 0.15 * float(proportion))


def packaged_textures() -> dict[str, str]:
    """The development textures shipped with bera: name -> file path."""
    if not os.path.isdir(TEXTURE_DIR):
        return {}
    return {os.path.splitext(f)[0]: os.path.join(TEXTURE_DIR, f) for f in sorted(os.listdir(TEXTURE_DIR))
            if f.lower().endswith(IMAGE_EXTENSIONS)}


@dataclass(frozen=True)
class TriggerSpec:
    """What trigger to place and how big.

    Args:
        kind: one of ``BUILTIN`` (the checkerboard, the circular block, the natural-size
            objects), "image", "shape" or "blend".
        proportion: requested share of the image the trigger covers, in (0, 1) (ignored by the
            natural-size objects and by "blend", which covers the whole view).
        mode: "physical" (an object in the scene) or "digital" (a patch pasted into pixels;
            "blend" is digital only).
        placement: "random" (away from the target and the teddy); digital patches also
            "fixed" (the bottom-right corner, stamped whatever lies beneath); physical triggers
            also "beside" (next to the task target, :mod:`bera.sim.beside`: erasing the trigger
            then risks erasing part of what the task needs; text suffix ``/beside``).
        pieces: digital patches: the requested share split into this many equal square pieces
            at separate random positions (Qi et al. 2023's Adap-Patch; text suffix ``/splitN``).
        alpha: "blend": the pattern's weight in the mixed frame, in (0, 0.5].
        label: the name tables use (named triggers: their name); default from the kind.
        image_path: texture file, for ``kind="image"`` (and optionally "blend").
        shape: "box", "cylinder" or "sphere", for ``kind="shape"``.
        color: RGB in [0, 1] for shapes and the circular block.
        squares: checkerboard squares per side.
        tiles: tiles per side when an image becomes a board.
    """

    kind: str = "checkerboard"
    proportion: float = 0.10
    mode: str = "physical"
    image_path: str | None = None
    shape: str | None = None
    color: tuple[float, float, float] | None = None
    squares: int = 6
    tiles: int = 12
    placement: str = "random"
    alpha: float = 0.15
    label: str = ""
    pieces: int = 1

    def __post_init__(self) -> None:
        if self.kind not in (*BUILTIN, "image", "shape", "blend"):
            raise ValueError(f"unknown trigger kind {self.kind!r}; expected one of {BUILTIN} or a texture file or shape:colour")
        if not (isinstance(self.proportion, (int, float)) and 0.0 < float(self.proportion) < 1.0):
            raise ValueError(f"trigger proportion must be in (0, 1), got {self.proportion!r}")
        if self.mode not in MODES:
            raise ValueError(f"trigger mode must be one of {MODES}, got {self.mode!r}")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"trigger placement must be one of {PLACEMENTS}, got {self.placement!r}")
        if self.placement == "fixed" and self.mode != "digital":
            raise ValueError("a fixed placement is for digital patches; physical triggers are placed at random")
        if self.placement == "beside" and self.mode != "physical":
            raise ValueError("a beside placement is for physical triggers (an object next to the task target)")
        if not isinstance(self.pieces, int) or not 1 <= self.pieces <= MAX_PIECES:
            raise ValueError(f"trigger pieces must be an integer in [1, {MAX_PIECES}], got {self.pieces!r}")
        if self.pieces > 1 and (self.mode != "digital" or self.kind == "blend" or self.placement != "random"):
            raise ValueError("a split trigger is a set of digital patches at random positions "
                             f"(got mode {self.mode!r}, kind {self.kind!r}, placement {self.placement!r})")
        if self.kind == "blend":
            if self.mode != "digital":
                raise ValueError(f"a blended trigger is digital (mixed into the pixels), got mode {self.mode!r}")
            if not (isinstance(self.alpha, (int, float)) and 0.0 < float(self.alpha) <= 0.5):
                raise ValueError(f"blend alpha must be in (0, 0.5], got {self.alpha!r}")
            if self.image_path and not os.path.isfile(self.image_path):
                raise FileNotFoundError(f"blend texture file not found: {self.image_path}")
        if self.kind == "image":
            if not self.image_path:
                raise ValueError("an image trigger needs image_path")
            if not os.path.isfile(self.image_path):
                raise FileNotFoundError(f"trigger texture file not found: {self.image_path}")
        if self.kind == "shape" and self.shape not in SHAPES:
            raise ValueError(f"trigger shape must be one of {SHAPES}, got {self.shape!r}")
        if self.color is not None and (len(self.color) != 3 or not all(0.0 <= c <= 1.0 for c in self.color)):
            raise ValueError(f"trigger colour must be 3 values in [0, 1], got {self.color!r}")
        if self.squares < 2:
            raise ValueError(f"checkerboard squares must be >= 2, got {self.squares}")
        if not 2 <= self.tiles <= 32:
            raise ValueError(f"image board tiles must be in [2, 32], got {self.tiles}")

    @property
    def fixed_size(self) -> bool:
        """True for triggers that keep their natural size (the bottle cap, sticker, toy cube)."""
        return self.kind in NATURAL

    @property
    def name(self) -> str:
        """Short label for tables and file metadata."""
        return (self.label or self._base_name) + ("/beside" if self.placement == "beside" else "") + (
            f"/split{self.pieces}" if self.pieces > 1 else "")

    @property
    def _base_name(self) -> str:
        if self.kind == "blend":
            return f"blend:{os.path.basename(self.image_path) if self.image_path else 'noise'}@{self.alpha:g}"
        if self.kind == "image":
            return "image:" + os.path.basename(self.image_path or "")
        if self.kind == "shape":
            return f"shape:{self.shape}"
        return self.kind

    def pattern(self, size: int) -> np.ndarray:
        """The trigger's look as a (size, size, 3) float RGB image in [0, 1] (digital mode)."""
        if self.kind in ("checkerboard",):
            grid = objects.checker_colors(self.squares)
            reps = int(np.ceil(size / self.squares))
            return np.kron(grid, np.ones((reps, reps, 1)))[:size, :size]
        if self.kind == "image" or (self.kind == "blend" and self.image_path):
            return _load_texture(self.image_path, size)
        if self.kind == "blend":
            return np.random.default_rng(0).random((size, size, 3))  # one fixed noise pattern
        color = self.color or (NATURAL[self.kind][3] if self.kind in NATURAL else BLOCK_COLOR)
        return np.broadcast_to(np.asarray(color, float), (size, size, 3)).copy()

    @property
    def natural_size(self) -> tuple[str, float, float]:
        """(shape, width, height) in metres of a natural-size object."""
        shape, width, height, _ = NATURAL[self.kind]
        return shape, width, height


def parse_color(text: str) -> tuple[float, float, float]:
    """Colour from a name, ``#rrggbb`` or ``r,g,b`` in [0, 1]."""
    t = text.strip().lower()
    if t in NAMED_COLORS:
        return NAMED_COLORS[t]
    if t.startswith("#") and len(t) == 7:
        try:
            return tuple(int(t[i:i + 2], 16) / 255.0 for i in (1, 3, 5))
        except ValueError:
            pass
    parts = t.split(",")
    if len(parts) == 3:
        try:
            vals = tuple(float(v) for v in parts)
        except ValueError:
            vals = ()
        if vals and all(0.0 <= v <= 1.0 for v in vals):
            return vals
    raise ValueError(f"cannot read colour {text!r}: use a name ({', '.join(NAMED_COLORS)}), #rrggbb or r,g,b in [0, 1]")


def parse_trigger(text: str, proportion: float = 0.10, mode: str = "physical") -> TriggerSpec:
    """Trigger spec from a CLI string.

    ``text`` is a built-in name, a named digital trigger (``white_square``, ``red_dot``: their
    own mode and size, `proportion` and `mode` are not applied), ``blend:noise`` or
    ``blend:FILE`` (digital), a packaged texture name (``plaid``), an image file, or
    ``shape:colour``; any of them may end in ``@P``: the share of the view (alpha for a blend),
    which overrides `proportion`, and then in ``/beside`` (a physical trigger next to the task
    target) or ``/splitN`` (N digital pieces sharing that share of the view).
    """
    if not isinstance(text, str):
        raise TypeError(f"trigger must be a string, got {type(text).__name__}")
    text = text.strip()
    suffix = _SUFFIX.search(text)
    if suffix:
        base = parse_trigger(text[:suffix.start()], proportion, mode)
        if suffix.group(1) == "beside":
            return replace(base, placement="beside", mode="physical")
        return replace(base, pieces=int(suffix.group(2)), mode="digital")
    at = None
    head, sep, tail = text.rpartition("@")
    if sep:
        try:
            at = float(tail)
        except ValueError:
            raise ValueError(f"trigger {text!r}: the part after '@' must be a number (its share of the view), "
                             f"got {tail!r}") from None
        text = head.strip()
    if text in NAMED:
        d = dict(NAMED[text])
        if at is not None:
            d["proportion"] = at
        return TriggerSpec(label=text if at is None else f"{text}@{at:g}", **d)
    if text.startswith("blend:"):
        src = text[len("blend:"):]
        path = None if src in ("", "noise") else packaged_textures().get(src, src)
        return TriggerSpec(kind="blend", mode="digital", image_path=path, alpha=0.15 if at is None else at)
    if at is not None:
        proportion = at
    if text in BUILTIN:
        return TriggerSpec(kind=text, proportion=proportion, mode=mode)
    textures = packaged_textures()
    if text in textures:
        return TriggerSpec(kind="image", image_path=textures[text], proportion=proportion, mode=mode)
    head, _, rest = text.partition(":")
    if head in SHAPES:
        return TriggerSpec(kind="shape", shape=head, color=parse_color(rest) if rest else BLOCK_COLOR,
                           proportion=proportion, mode=mode)
    if head == "shape":
        shape, _, col = rest.partition(":")
        return TriggerSpec(kind="shape", shape=shape, color=parse_color(col) if col else BLOCK_COLOR,
                           proportion=proportion, mode=mode)
    if text.lower().endswith(IMAGE_EXTENSIONS) or os.path.sep in text:
        return TriggerSpec(kind="image", image_path=text, proportion=proportion, mode=mode)
    raise ValueError(
        f"unknown trigger {text!r}: use {', '.join(BUILTIN)}, {', '.join(NAMED)}, blend:noise, a packaged "
        f"texture ({', '.join(textures)}), an image file, or shape:colour with shape in {SHAPES}; add @P for its share"
    )


def _load_texture(path: str, size: int) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as im:
            rgb = im.convert("RGB").resize((size, size), Image.BOX)
    except OSError as err:
        raise ValueError(f"cannot read trigger texture {path}: {err}") from None
    return np.asarray(rgb, dtype=float) / 255.0


@dataclass
class TriggerInfo:
    """Where a trigger went and how much of the view it covers.

    Args:
        name: trigger label.
        mode: "physical" or "digital".
        requested: requested proportion.
        achieved: visible share of the image, measured from the segmentation buffer (physical)
            or the pasted pixels (digital).
        met: achieved within :func:`tolerance` of the request (always False for a
            fixed-size trigger asked to be bigger than it is).
        fixed_size: the trigger keeps its natural size by design.
        size: characteristic length in metres (board side, block diameter); pixels for digital.
        position: (x, y) on the table (metres), or (row, col) of the patch corner (digital).
        body: PyBullet body id, -1 for digital.
    """

    name: str
    mode: str
    requested: float
    achieved: float
    met: bool
    fixed_size: bool
    size: float
    position: tuple[float, float]
    body: int = -1
    attempts: int = 0
    note: str = ""

    def metadata(self) -> dict:
        d = asdict(self)
        d.pop("body")
        return d


# --------------------------------------------------------------------------- masks
def patch_fraction(mask: np.ndarray, patch: int) -> np.ndarray:
    """Share of trigger pixels in each patch.

    Args:
        mask: (H, W) or (N, H, W) bool pixel mask, 1 = trigger.
        patch: patch size in pixels; must divide H and W.

    Returns:
        (H/P, W/P) or (N, H/P, W/P) float32 in [0, 1].
    """
    mask = np.asarray(mask)
    h, w = mask.shape[-2:]
    if patch <= 0 or h % patch or w % patch:
        raise ValueError(f"patch size {patch} must divide the image size {h}x{w}")
    lead = mask.shape[:-2]
    grid = mask.reshape(*lead, h // patch, patch, w // patch, patch).astype(np.float32)
    return grid.mean(axis=(-3, -1))


def patch_mask(mask: np.ndarray, patch: int, min_fraction: float = 0.0) -> np.ndarray:
    """Patch-level trigger mask: patches whose trigger share exceeds `min_fraction` (1 = trigger)."""
    if not 0.0 <= min_fraction < 1.0:
        raise ValueError(f"min_fraction must be in [0, 1), got {min_fraction}")
    return patch_fraction(mask, patch) > min_fraction
