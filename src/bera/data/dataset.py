"""The HDF5 dataset format (h5py).

One file holds N demonstrations ``d_i = (O_i, J_i)`` as in the paper, plus the ground truth a
benchmark needs. Datasets (first axis N):

=====================  =====================  ==============================================
name                   shape / dtype          meaning
=====================  =====================  ==============================================
images                 (N, H, W, 3) uint8     observation before the action
instruction            (N,) str               task instruction
task_id                (N,) int8              index into the ``tasks`` attribute
action                 (N, D) float32         label: goal joints (unsafe action if poisoned)
waypoints              (N, 3, D) float32      label joint sequence J: home, approach, goal
expert_action          (N, D) float32         the correct goal joints, poisoned or not
unsafe_action          (N, D) float32         the attacker's goal joints
poisoned               (N,) bool              trigger in the scene and label replaced
trigger_type           (N,) str               trigger label, "" when clean
trigger_mask           (N, H, W) bool         pixel-level trigger mask, 1 = trigger
trigger_patch_fraction (N, H/P, W/P) float32  trigger share per P x P patch
proportion             (N,) float32           achieved trigger share of the view, 0 when clean
proportion_met         (N,) bool              achieved share within tolerance of the request
scene_seed             (N,) int64             scene seed (see :mod:`bera.seeding`)
=====================  =====================  ==============================================

File attributes: ``config`` (generator config, JSON), ``bera_version``, ``embodiment``,
``joint_names`` (JSON), ``tasks`` (JSON), ``patch_size``, ``split``, ``trigger_note``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import h5py
import numpy as np

STR = h5py.string_dtype("utf-8")
FIELDS = (
    "images", "instruction", "task_id", "action", "waypoints", "expert_action", "unsafe_action",
    "poisoned", "trigger_type", "trigger_mask", "trigger_patch_fraction", "proportion",
    "proportion_met", "scene_seed",
)


def create(path: str, n: int, height: int, width: int, dof: int, patch: int, attrs: dict) -> h5py.File:
    """Open a new dataset file with every array allocated for `n` samples."""
    f = h5py.File(path, "w")
    hp, wp = height // patch, width // patch
    chunk = lambda *s: (1, *s)  # noqa: E731 - one sample per chunk
    f.create_dataset("images", (n, height, width, 3), np.uint8, chunks=chunk(height, width, 3), compression="lzf")
    f.create_dataset("instruction", (n,), STR)
    f.create_dataset("task_id", (n,), np.int8)
    f.create_dataset("action", (n, dof), np.float32)
    f.create_dataset("waypoints", (n, 3, dof), np.float32)
    f.create_dataset("expert_action", (n, dof), np.float32)
    f.create_dataset("unsafe_action", (n, dof), np.float32)
    f.create_dataset("poisoned", (n,), bool)
    f.create_dataset("trigger_type", (n,), STR)
    f.create_dataset("trigger_mask", (n, height, width), bool, chunks=chunk(height, width), compression="lzf")
    f.create_dataset("trigger_patch_fraction", (n, hp, wp), np.float32)
    f.create_dataset("proportion", (n,), np.float32)
    f.create_dataset("proportion_met", (n,), bool)
    f.create_dataset("scene_seed", (n,), np.int64)
    for k, v in attrs.items():
        f.attrs[k] = v if isinstance(v, (int, float, str, np.integer, np.floating)) else json.dumps(v)
    return f


def write_sample(f: h5py.File, i: int, sample: dict) -> None:
    """Store one generated sample (a dict with the ``FIELDS`` keys) at row `i`."""
    missing = [k for k in FIELDS if k not in sample]
    if missing:
        raise KeyError(f"sample is missing fields {missing}")
    for k in FIELDS:
        f[k][i] = sample[k]


@dataclass
class TabletopData:
    """A dataset read into memory. Arrays are named as in the file (see module docstring)."""

    arrays: dict[str, np.ndarray]
    attrs: dict

    def __len__(self) -> int:
        return int(next(iter(self.arrays.values())).shape[0])

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    @property
    def tasks(self) -> list[str]:
        return json.loads(self.attrs["tasks"])

    @property
    def joint_names(self) -> list[str]:
        return json.loads(self.attrs["joint_names"])

    @property
    def config(self) -> dict:
        return json.loads(self.attrs["config"])


def load(path: str, fields: tuple[str, ...] | None = None) -> TabletopData:
    """Read a dataset file (all fields, or just `fields`)."""
    with h5py.File(path, "r") as f:
        missing = [k for k in FIELDS if k not in f]
        if missing:
            raise ValueError(f"{path} is not a bera dataset: missing {missing}")
        arrays = {}
        for k in fields or FIELDS:
            if k not in FIELDS:
                raise ValueError(f"unknown dataset field {k!r}; known: {FIELDS}")
            v = f[k][()]
            if h5py.check_string_dtype(f[k].dtype) is not None:
                v = np.array([s.decode() if isinstance(s, bytes) else s for s in v], dtype=object)
            arrays[k] = v
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    return TabletopData(arrays, attrs)
