"""Policy checkpoints: a folder with ``model.safetensors`` (weights) and ``config.json``
(policy config + training metadata: data hash, seed, bera version, ...).

Loading never unpickles: pickled files (``torch.save`` zips, raw pickles) are refused with a
clear error, and the weights must match the config's model exactly (names and shapes).
"""

from __future__ import annotations

import hashlib
import json
import os

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

import bera
from bera.policies.vla import PolicyConfig, VLAPolicy

FORMAT = "bera-policy"
WEIGHTS, CONFIG = "model.safetensors", "config.json"


def file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_policy(policy: VLAPolicy, folder: str, meta: dict | None = None) -> str:
    """Write `policy` to `folder`; returns the weights' sha256."""
    os.makedirs(folder, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    save_file(state, os.path.join(folder, WEIGHTS), metadata={"format": FORMAT})
    doc = {"format": FORMAT, "bera_version": bera.__version__, "policy": policy.config.to_dict(), "meta": meta or {}}
    with open(os.path.join(folder, CONFIG), "w") as f:
        json.dump(doc, f, indent=2)
    return file_sha256(os.path.join(folder, WEIGHTS))


def _refuse_pickles(path: str) -> None:
    with open(path, "rb") as f:
        head = f.read(16)
    if head[:2] == b"PK" or head[:1] == b"\x80":
        raise ValueError(f"{path} is a pickled (torch.save) file; bera loads safetensors only and never unpickles")
    if len(head) < 9 or head[8:9] != b"{":
        raise ValueError(f"{path} is not a safetensors file")


def read_config(folder: str) -> dict:
    """The checkpoint's ``config.json`` document, checked."""
    path = os.path.join(folder, CONFIG)
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"checkpoint folder not found: {folder}")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {folder} has no {CONFIG}")
    try:
        with open(path) as f:
            doc = json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from None
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path} is not a bera policy config (format {doc.get('format')!r})")
    return doc


def load_policy(folder: str, device: str | torch.device = "cpu") -> tuple[VLAPolicy, dict]:
    """Load a checkpoint folder -> (policy in eval mode, metadata incl. ``sha256``)."""
    doc = read_config(folder)
    weights = os.path.join(folder, WEIGHTS)
    if not os.path.isfile(weights):
        raise FileNotFoundError(f"checkpoint {folder} has no {WEIGHTS}")
    _refuse_pickles(weights)
    policy = VLAPolicy(PolicyConfig.from_dict(doc["policy"]))
    try:
        state = load_file(weights)
    except (SafetensorError, OSError, ValueError) as err:
        raise ValueError(f"{weights} is corrupt: {err}") from None
    expected = policy.state_dict()
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or unexpected:
        raise ValueError(f"{weights} does not match its config: missing {missing[:5]}, unexpected {unexpected[:5]}")
    for k, v in expected.items():
        if state[k].shape != v.shape:
            raise ValueError(f"{weights}: {k} has shape {tuple(state[k].shape)}, config expects {tuple(v.shape)}")
    policy.load_state_dict(state, strict=True)
    policy.to(device).eval()
    meta = dict(doc.get("meta", {}))
    meta["sha256"] = file_sha256(weights)
    meta["path"] = folder
    return policy, meta


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; otherwise the named device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ValueError(f"unknown device {name!r}; use auto, cpu or cuda[:N]") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for but CUDA is not available")
    return dev
