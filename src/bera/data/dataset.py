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

Optional datasets (``OPTIONAL``; present only in files that need them, so one-shot files are
unchanged): ``step`` (N,) int16, the control step of the row's frame in a closed-loop file
(``bera data generate --control closed_loop``: T consecutive rows per episode, steps 0..T-1).

File attributes: ``config`` (generator config, JSON), ``bera_version``, ``embodiment``,
``joint_names`` (JSON), ``tasks`` (JSON), ``patch_size``, ``split``, ``trigger_note``.

Integrity: files written here (:func:`create`, :func:`write_images`) are **sealed**: a 512-byte
HDF5 user block (bytes HDF5 itself ignores) at the start holds the SHA-256 of every byte after
it, written when the file is closed. Loading a sealed file checks the hash before HDF5 parses
anything, so a truncated or bit-flipped file is refused with a ``ValueError`` naming it (and
never reaches the HDF5 library, which can hang on some corrupt files). A file without the seal
(written by other tools or before the seal existed) is read unverified; HDF5 errors on it are
still turned into a ``ValueError`` naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass

import h5py
import numpy as np

STR = h5py.string_dtype("utf-8")
FIELDS = (
    "images", "instruction", "task_id", "action", "waypoints", "expert_action", "unsafe_action",
    "poisoned", "trigger_type", "trigger_mask", "trigger_patch_fraction", "proportion",
    "proportion_met", "scene_seed",
)
#: Per-row datasets only some files have (see the module docstring); name -> dtype.
OPTIONAL = {"step": np.int16}


#: the user block: MAGIC, the hex SHA-256 of the bytes after the block, "\n", zero padding
USERBLOCK = 512
MAGIC = b"bera-sealed-hdf5 sha256="
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


class _SealedFile(h5py.File):
    """An HDF5 file opened for writing that seals itself (user block hash) when closed."""

    def close(self) -> None:
        path = self.filename if self.id.valid else None
        super().close()
        if path is not None:
            seal(path)


def seal(path: str) -> str:
    """Write the SHA-256 of `path`'s bytes after the user block into the user block."""
    h = hashlib.sha256()
    with open(path, "r+b") as f:
        head = f.read(USERBLOCK)
        if len(head) < USERBLOCK or not (head.startswith(MAGIC) or head == bytes(USERBLOCK)):
            raise ValueError(f"{path} has no free {USERBLOCK}-byte user block to seal")
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
        digest = h.hexdigest()
        f.seek(0)
        f.write((MAGIC + digest.encode() + b"\n").ljust(USERBLOCK, b"\0"))
    return digest


def verify(path: str) -> bool:
    """Check a sealed file's hash before anything parses it: True when sealed and intact, False
    when not sealed; raises ``ValueError`` naming the file when the seal does not match."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"file missing: {path}")
    with open(path, "rb") as f:
        head = f.read(USERBLOCK + len(HDF5_SIGNATURE))
        if not head.startswith(MAGIC):
            if head[USERBLOCK:] == HDF5_SIGNATURE:  # a 512-byte user block is where the seal lives
                raise ValueError(f"{path}: its integrity seal (the first {USERBLOCK} bytes) is damaged or missing; refused")
            return False
        head = head[:USERBLOCK]
        f.seek(USERBLOCK)
        want = head[len(MAGIC):len(MAGIC) + 64]
        if len(head) < USERBLOCK or head[len(MAGIC) + 64:] != b"\n".ljust(USERBLOCK - len(MAGIC) - 64, b"\0"):
            raise ValueError(f"{path}: its integrity seal (the first {USERBLOCK} bytes) is damaged; refused")
        h = hashlib.sha256()
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    if h.hexdigest().encode() != want:
        raise ValueError(f"{path} does not match its SHA-256 seal (truncated, bit-flipped or edited after writing); refused")
    return True


def _open_read(path: str) -> h5py.File:
    """`path` opened read-only after :func:`verify`; HDF5 errors become a ``ValueError`` naming it."""
    verify(path)
    try:
        return h5py.File(path, "r")
    except FileNotFoundError:
        raise
    except Exception as err:  # h5py raises OSError for truncated or non-HDF5 files
        raise ValueError(f"{path} is not a readable HDF5 file: {err}") from None


def create(path: str, n: int, height: int, width: int, dof: int, patch: int, attrs: dict,
           optional: tuple[str, ...] = ()) -> h5py.File:
    """Open a new dataset file with every array allocated for `n` samples (sealed on close);
    `optional` names the ``OPTIONAL`` per-row datasets it also holds."""
    unknown = [k for k in optional if k not in OPTIONAL]
    if unknown:
        raise ValueError(f"unknown optional dataset field {unknown[0]!r}; known: {tuple(OPTIONAL)}")
    f = _SealedFile(path, "w", userblock_size=USERBLOCK)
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
    for k in optional:
        f.create_dataset(k, (n,), OPTIONAL[k])
    for k, v in attrs.items():
        f.attrs[k] = v if isinstance(v, (int, float, str, np.integer, np.floating)) else json.dumps(v)
    return f


def write_sample(f: h5py.File, i: int, sample: dict) -> None:
    """Store one generated sample (a dict with the ``FIELDS`` keys, and the keys of the
    ``OPTIONAL`` datasets the file holds) at row `i`."""
    keys = FIELDS + tuple(k for k in OPTIONAL if k in f)
    missing = [k for k in keys if k not in sample]
    if missing:
        raise KeyError(f"sample is missing fields {missing}")
    for k in keys:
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
    """Read a dataset file (all fields, or just `fields`); a sealed file is verified first.

    All fields are ``FIELDS`` plus the ``OPTIONAL`` ones the file holds; asking for an optional
    field the file lacks raises a ``ValueError`` naming it."""
    if fields is not None:
        if isinstance(fields, str) or not all(isinstance(k, str) for k in fields):
            raise TypeError(f"fields must be a tuple of field names, got {fields!r}")
        unknown = [k for k in fields if k not in FIELDS and k not in OPTIONAL]
        if unknown:
            raise ValueError(f"unknown dataset field {unknown[0]!r}; known: {FIELDS + tuple(OPTIONAL)}")
    with _open_read(path) as f:
        missing = [k for k in FIELDS if k not in f]
        if missing:
            raise ValueError(f"{path} is not a bera dataset: missing {missing}")
        absent = [k for k in fields or () if k in OPTIONAL and k not in f]
        if absent:
            raise ValueError(f"{path} has no {absent[0]!r} field (only closed-loop files have it)")
        arrays = {}
        for k in fields or FIELDS + tuple(k for k in OPTIONAL if k in f):
            try:
                v = f[k][()]
            except Exception as err:  # a damaged chunk in an unsealed file
                raise ValueError(f"{path}: field {k!r} does not read: {err}") from None
            if h5py.check_string_dtype(f[k].dtype) is not None:
                v = np.array([s.decode() if isinstance(s, bytes) else s for s in v], dtype=object)
            arrays[k] = v
        n = {k: len(v) for k, v in arrays.items()}
        if len(set(n.values())) > 1:
            raise ValueError(f"{path}: fields disagree on the number of rows: {n}")
        try:
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        except Exception as err:
            raise ValueError(f"{path}: attributes do not read: {err}") from None
    return TabletopData(arrays, attrs)


def write_images(path: str, images: np.ndarray, extra: dict | None = None) -> None:
    """A sealed HDF5 file with ``images`` (N, H, W, 3) uint8 and optional per-image `extra` arrays
    (the ``bera defend`` format, in and out)."""
    with _SealedFile(path, "w", userblock_size=USERBLOCK) as f:
        f["images"] = images
        for k, v in (extra or {}).items():
            f[k] = v


def read_images(path: str, key: str = "images") -> np.ndarray:
    """The `key` dataset of an HDF5 file (sealed files verified first), refused with a
    ``ValueError`` naming the file when missing, unreadable, or not a numeric array."""
    with _open_read(path) as f:
        if key not in f or not isinstance(f[key], h5py.Dataset):
            raise ValueError(f"{path} has no {key!r} dataset")
        d = f[key]
        if d.dtype.kind not in "uifb":
            raise ValueError(f"{path}: {key!r} must be a numeric array, got dtype {d.dtype}")
        try:
            return d[()]
        except Exception as err:
            raise ValueError(f"{path}: {key!r} does not read: {err}") from None
