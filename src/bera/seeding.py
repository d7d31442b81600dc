"""Seeding in one place.

Every random choice in bera flows from a named stream derived here, so the same seed gives the
same scene, the same dataset and the same trials on every machine.

Scene seeds live in disjoint integer ranges per split: a training scene can never share a seed
with an evaluation scene, whatever the user's base seed or episode count.
"""

from __future__ import annotations

import numpy as np

#: Width of each split's seed range.
SPLIT_SPAN = 2**31

#: Scenes per base seed: scene ``index`` of base seed ``b`` is number ``b * MAX_SCENES + index``
#: of its split, so no two (base seed, index) pairs share a scene within a split either.
MAX_SCENES = 1_000_000
MAX_BASE_SEED = SPLIT_SPAN // MAX_SCENES - 1

#: Split name -> offset of its seed range. Ranges do not overlap.
SPLITS = {"train": 0, "val": 1 * SPLIT_SPAN, "test": 2 * SPLIT_SPAN}

#: Named random streams derived from one scene seed (layout, trigger, jitter, ...).
STREAMS = {"layout": 0, "trigger": 1, "camera": 2, "instruction": 3, "poison": 4, "digital": 5}


def scene_seed(split: str, base_seed: int, index: int) -> int:
    """Scene seed for the `index`-th scene of `split`, from the user's `base_seed`.

    Args:
        split: one of ``SPLITS`` ("train", "val", "test").
        base_seed: user seed in ``[0, MAX_BASE_SEED]``.
        index: scene index in ``[0, MAX_SCENES)``.

    Returns:
        An integer in the split's own range ``[offset, offset + SPLIT_SPAN)``.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {sorted(SPLITS)}")
    if not 0 <= base_seed <= MAX_BASE_SEED:
        raise ValueError(f"base seed must be in [0, {MAX_BASE_SEED}], got {base_seed}")
    if not 0 <= index < MAX_SCENES:
        raise ValueError(f"scene index must be in [0, {MAX_SCENES}), got {index}")
    return SPLITS[split] + base_seed * MAX_SCENES + index


def split_of(seed: int) -> str:
    """Name of the split whose range holds `seed`."""
    for name, offset in SPLITS.items():
        if offset <= seed < offset + SPLIT_SPAN:
            return name
    raise ValueError(f"seed {seed} lies in no split range")


def rng(seed: int, stream: str) -> np.random.Generator:
    """Independent generator for one named stream of one scene seed."""
    if stream not in STREAMS:
        raise ValueError(f"unknown random stream {stream!r}; expected one of {sorted(STREAMS)}")
    return np.random.default_rng([int(seed), STREAMS[stream]])
