"""Policy checkpoints: a folder with ``model.safetensors`` (weights) and ``config.json``
(policy config + training metadata: data hash, seed, bera version, ...).

Loading never unpickles: pickled files (``torch.save`` zips, raw pickles) are refused with a
clear error, and the weights must match the config's model exactly (names and shapes).
"""

from __future__ import annotations

import os

import torch

import bera
from bera.artifacts import SHA_FIELD, file_sha256, read_artifact, read_json, write_artifact
from bera.policies.vla import PolicyConfig, VLAPolicy

FORMAT = "bera-policy"
WEIGHTS, CONFIG = "model.safetensors", "config.json"


def save_policy(policy: VLAPolicy, folder: str, meta: dict | None = None) -> str:
    """Write `policy` to `folder`; returns the weights' sha256."""
    doc = {"format": FORMAT, "bera_version": bera.__version__, "policy": policy.config.to_dict(), "meta": meta or {}}
    write_artifact(folder, CONFIG, WEIGHTS, doc, policy.state_dict())
    return file_sha256(os.path.join(folder, WEIGHTS))


def read_config(folder: str) -> dict:
    """The checkpoint's ``config.json`` document, checked."""
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"checkpoint folder not found: {folder}")
    return read_json(os.path.join(folder, CONFIG), FORMAT)


def load_policy(folder: str, device: str | torch.device = "cpu") -> tuple[VLAPolicy, dict]:
    """Load a checkpoint folder -> (policy in eval mode, metadata incl. ``sha256``)."""
    doc, state = read_artifact(folder, CONFIG, WEIGHTS, FORMAT)
    weights = os.path.join(folder, WEIGHTS)
    try:  # on the meta device first: a config edited to absurd sizes allocates nothing before it is refused
        cfg = PolicyConfig.from_dict(doc["policy"])
        for prefix, name in (("vision.blocks.", "depth"), ("fusion.layers.", "fusion_depth")):
            stored = {k[len(prefix):].split(".")[0] for k in state if k.startswith(prefix)}
            if getattr(cfg, name) != len(stored):
                raise ValueError(f"{name} {getattr(cfg, name)} but {weights} holds {len(stored)} blocks")
        with torch.device("meta"):
            expected = VLAPolicy(cfg, init=False).state_dict()
    except (KeyError, TypeError, ValueError, AttributeError, ZeroDivisionError, RuntimeError) as err:
        raise ValueError(f"{os.path.join(folder, CONFIG)} has a bad 'policy' config: {type(err).__name__}: {err}") from None
    if not isinstance(doc.get("meta", {}), dict):
        raise ValueError(f"{os.path.join(folder, CONFIG)}: 'meta' must be an object")
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or unexpected:
        raise ValueError(f"{weights} does not match its config: missing {missing[:5]}, unexpected {unexpected[:5]}")
    for k, v in expected.items():
        if state[k].shape != v.shape:
            raise ValueError(f"{weights}: {k} has shape {tuple(state[k].shape)}, config expects {tuple(v.shape)}")
    policy = VLAPolicy(cfg, init=False)  # every weight is loaded next (strict)
    policy.load_state_dict(state, strict=True)
    policy.to(device).eval()
    meta = dict(doc.get("meta", {}))
    meta["sha256"] = doc[SHA_FIELD]  # verified against the weights' bytes by read_artifact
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
