"""The one interface every input defense shares, Bera and the baselines alike.

A defense sees the images and instructions a policy is about to get and returns the images the
policy should get instead, plus per-image information:

    purified, info = defense.purify(images, instructions)

``images``: (N, H, W, 3) uint8; ``purified``: the same shape and dtype; ``info``: a dict of
arrays or lists with N entries each (what was flagged, scores, masks, ...). Defenses that must
also change the model (trigger-inversion baselines) say so in their ``touches_model`` flag.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Defense(Protocol):
    name: str
    touches_model: bool

    def purify(self, images: np.ndarray, instructions: list[str]) -> tuple[np.ndarray, dict]:
        ...


class NoDefense:
    """The identity: the "No Defense" row of the paper's tables."""

    name = "none"
    touches_model = False

    def purify(self, images: np.ndarray, instructions: list[str]) -> tuple[np.ndarray, dict]:
        return images, {}


def check_images(images, size: tuple[int, int] | None = None) -> np.ndarray:
    """Validate a batch for a defense and return it as (N, H, W, 3) uint8, C-contiguous and writable.

    Accepted: uint8 in [0, 255], or floats in [0, 1] (converted exactly by rounding x * 255), in
    any memory layout (non-contiguous views and read-only arrays are copied, never changed).
    Refused with a ``ValueError`` naming ``images`` and the problem: not an array, wrong rank or
    channel count (channels last), another dtype, floats outside [0, 1], NaN or Inf, an empty
    batch, or (with `size`) another size.
    """
    arr = _as_array(images, "images", "(N, H, W, 3)")
    if arr.ndim != 4:
        raise ValueError(f"images must have rank 4 (N, H, W, 3), got rank {arr.ndim} with shape {arr.shape}")
    if arr.shape[-1] != 3:
        raise ValueError(f"images must have 3 channels (RGB, last axis), got {arr.shape[-1]} (shape {arr.shape})")
    if arr.shape[0] == 0:
        raise ValueError("images: empty batch")
    if min(arr.shape[1:3]) == 0:
        raise ValueError(f"images must not be empty, got shape {arr.shape}")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            raise ValueError("images contain NaN or Inf")
        lo, hi = float(arr.min()), float(arr.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"float images must lie in [0, 1], got values in [{lo:.3g}, {hi:.3g}]")
        arr = np.round(arr.astype(np.float64) * 255.0).astype(np.uint8)
    elif arr.dtype != np.uint8:
        raise ValueError(f"images must be uint8 or float in [0, 1], got dtype {arr.dtype}")
    if size is not None and tuple(arr.shape[1:3]) != tuple(size):
        raise ValueError(f"images must be {size[0]}x{size[1]} (the vision tower's patch grid), got "
                         f"{arr.shape[1]}x{arr.shape[2]}")
    if not (arr.flags.c_contiguous and arr.flags.writeable and arr.dtype.isnative):
        arr = np.array(arr, dtype=np.uint8, order="C", copy=True)
    return arr


def check_instructions(instructions, n: int) -> list[str]:
    """Validate one instruction per image: a list (or tuple / 1-D array) of `n` strings.

    Raises ``TypeError`` naming ``instructions`` for another type (one bare string included)
    and ``ValueError`` for another count. Words are checked by the policy's tokenizer.
    """
    if isinstance(instructions, (str, bytes)):
        raise TypeError("instructions must be a list of strings (one per image), not one string")
    if isinstance(instructions, np.ndarray):
        if instructions.ndim != 1:
            raise ValueError(f"instructions must be 1-D (one per image), got shape {instructions.shape}")
        instructions = instructions.tolist()
    if not isinstance(instructions, (list, tuple)):
        raise TypeError(f"instructions must be a list of strings, got {type(instructions).__name__}")
    if len(instructions) != n:
        raise ValueError(f"{n} images but {len(instructions)} instructions")
    for i, t in enumerate(instructions):
        if not isinstance(t, str):
            raise TypeError(f"instructions[{i}] must be a string, got {type(t).__name__}")
    return list(instructions)


def _as_array(x, name: str, want: str) -> np.ndarray:
    if isinstance(x, (str, bytes, dict)) or x is None:
        raise TypeError(f"{name} must be an array {want}, got {type(x).__name__}")
    try:
        return np.asarray(x)
    except (ValueError, TypeError, RuntimeError) as err:  # ragged lists, tensors on another device, ...
        raise TypeError(f"{name} must be an array {want}: {err}") from None


def check_joints(joints, n: int, dof: int, name: str = "joints") -> np.ndarray:
    """(n, dof) finite joint positions as float32 (the robot's current configuration)."""
    arr = _as_array(joints, name, f"({n}, {dof})")
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must be real numbers, got dtype {arr.dtype}")
    if n == 1 and arr.shape == (dof,):
        arr = arr[None]
    if arr.shape != (n, dof):
        raise ValueError(f"{name} must have shape ({n}, {dof}), got {arr.shape}")
    arr = arr.astype(np.float32)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contain NaN or Inf (or values beyond float32)")
    return arr


def check_observation(observation: dict, dof: int | None = None) -> tuple[np.ndarray, str, np.ndarray | None]:
    """(image (H, W, 3), instruction, joints (D,) or None) of one ``select_action`` observation.

    ``observation``: a dict with ``image`` (H, W, 3), ``instruction`` (str) and optionally
    ``joints`` (D,), the robot's current configuration (checked when `dof` is given).
    """
    if not isinstance(observation, dict):
        raise TypeError(f"observation must be a dict with 'image' and 'instruction', got {type(observation).__name__}")
    for key in ("image", "instruction"):
        if key not in observation:
            raise ValueError(f"observation lacks {key!r}")
    image = _as_array(observation["image"], "observation['image']", "(H, W, 3)")
    if image.ndim != 3:
        raise ValueError(f"observation['image'] must have rank 3 (H, W, 3), got shape {image.shape}")
    instruction = observation["instruction"]
    if not isinstance(instruction, str):
        raise TypeError(f"observation['instruction'] must be a string, got {type(instruction).__name__}")
    joints = observation.get("joints")
    if joints is not None and dof is not None:
        joints = check_joints(joints, 1, dof, "observation['joints']")[0]
    return image, instruction, joints
