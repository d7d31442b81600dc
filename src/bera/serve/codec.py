"""Images and joints on the wire: what ``POST /act`` accepts and what the client sends.

An image arrives as the bytes of a PNG or JPEG file, or as a uint8 array: a ``.npy`` file
(read with ``allow_pickle=False``: nothing a caller sends is ever unpickled) or, in a JSON
body, nested lists ``[[[r, g, b], ...], ...]``. Every decoder returns (H, W, 3) uint8 or raises
:class:`BadInput` naming the field and the value that was wrong.
"""

from __future__ import annotations

import io
import json
import math

import numpy as np

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
NPY_MAGIC = b"\x93NUMPY"
#: Largest image side accepted before anything is decoded (a decompression bomb is refused).
MAX_SIDE = 4096


class BadInput(ValueError):
    """A request the server refuses, with the HTTP status to answer (4xx) and a message."""

    def __init__(self, message: str, status: int = 422):
        super().__init__(message)
        self.status = status


def _rgb(arr: np.ndarray, field: str) -> np.ndarray:
    """(H, W, 3) uint8 from a decoded (H, W), (H, W, 3) or (H, W, 4) uint8 array."""
    if arr.dtype != np.uint8:
        raise BadInput(f"{field}: the array must be uint8, got {arr.dtype}")
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 3 or arr.shape[-1] not in (3, 4):
        raise BadInput(f"{field}: expected an (H, W, 3) RGB image, got shape {tuple(arr.shape)}")
    if not (0 < arr.shape[0] <= MAX_SIDE and 0 < arr.shape[1] <= MAX_SIDE):
        raise BadInput(f"{field}: image size {arr.shape[1]}x{arr.shape[0]} outside 1..{MAX_SIDE} px")
    return np.ascontiguousarray(arr[..., :3])


def decode_image_bytes(data: bytes, field: str = "image") -> np.ndarray:
    """(H, W, 3) uint8 from the bytes of a PNG, a JPEG or a ``.npy`` file.

    Args:
        data: the uploaded file's bytes.
        field: the form field, for messages.
    """
    if not data:
        raise BadInput(f"{field}: empty file")
    if data.startswith(NPY_MAGIC):
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError, EOFError) as err:
            raise BadInput(f"{field}: not a readable .npy array ({err})") from None
        return _rgb(np.asarray(arr), field)
    if not (data.startswith(PNG_MAGIC) or data.startswith(JPEG_MAGIC)):
        head = data[:16]
        raise BadInput(f"{field}: not a PNG, JPEG or .npy file (it starts with {head!r})", status=415)
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.width > MAX_SIDE or im.height > MAX_SIDE:
                raise BadInput(f"{field}: image size {im.width}x{im.height} outside 1..{MAX_SIDE} px")
            arr = np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        if isinstance(err, BadInput):
            raise
        raise BadInput(f"{field}: the {'PNG' if data.startswith(PNG_MAGIC) else 'JPEG'} file cannot be decoded ({err})") from None
    return _rgb(arr, field)


def decode_image_json(value, field: str = "image") -> np.ndarray:
    """(H, W, 3) uint8 from a JSON value: nested lists of integers in [0, 255]."""
    if not isinstance(value, list):
        raise BadInput(f"{field}: in a JSON body the image is nested lists [[[r, g, b], ...], ...] of uint8 "
                       f"(or send a PNG / JPEG as multipart form data), got {type(value).__name__}")
    try:
        arr = np.asarray(value)
    except ValueError as err:  # ragged lists
        raise BadInput(f"{field}: the nested lists are not a rectangular array ({err})") from None
    if arr.dtype.kind not in "iu":
        raise BadInput(f"{field}: expected integers in [0, 255], got elements of type {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() > 255):
        raise BadInput(f"{field}: values must lie in [0, 255], got [{arr.min()}, {arr.max()}]")
    return _rgb(arr.astype(np.uint8), field)


def decode_joints(value, field: str = "joints") -> np.ndarray:
    """(D,) float32 from a JSON list (or its text, as a form field sends it)."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            raise BadInput(f"{field}: expected a JSON list of numbers like [0.0, -0.5, ...], got {value[:80]!r}") from None
    if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise BadInput(f"{field}: expected a list of numbers, got {str(value)[:80]}")
    if not all(math.isfinite(v) for v in value):
        raise BadInput(f"{field}: contains NaN or Inf")
    return np.asarray(value, np.float32)


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 image (lossless: the server sees the same pixels)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def encode_npy(image: np.ndarray) -> bytes:
    """``.npy`` bytes of an (H, W, 3) uint8 image."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(image), allow_pickle=False)
    return buf.getvalue()


def jsonable(x):
    """`x` with numpy scalars / arrays turned into Python values and NaN / Inf into None."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
