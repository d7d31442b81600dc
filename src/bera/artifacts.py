"""Reading and writing bera's artifacts: a JSON document beside a safetensors file.

Policies, reconstructors and calibrations all use this pair. Loading checks the JSON's
``format`` tag, refuses pickled files (``torch.save`` zips, raw pickles) before anything is
parsed, and turns a corrupt file into a ``ValueError`` naming it. Nothing is ever unpickled.
"""

from __future__ import annotations

import json
import os

import torch
from safetensors.torch import load_file, save_file


def refuse_pickles(path: str) -> None:
    """Raise unless `path` starts like a safetensors file (and not like a pickle)."""
    with open(path, "rb") as f:
        head = f.read(16)
    if head[:2] == b"PK" or head[:1] == b"\x80":
        raise ValueError(f"{path} is a pickled (torch.save) file; bera loads safetensors only and never unpickles")
    if len(head) < 9 or head[8:9] != b"{":
        raise ValueError(f"{path} is not a safetensors file")


def read_json(path: str, fmt: str) -> dict:
    """The JSON document at `path`, checked for its ``format`` tag."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"file missing: {path}")
    try:
        with open(path) as f:
            doc = json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from None
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise ValueError(f"{path} is not a {fmt} document (format {doc.get('format') if isinstance(doc, dict) else None!r})")
    return doc


def read_tensors(path: str) -> dict[str, torch.Tensor]:
    """Tensors of a safetensors file; pickles and corrupt files are refused."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"file missing: {path}")
    refuse_pickles(path)
    try:
        return load_file(path)
    except Exception as err:  # safetensors raises its own error types
        raise ValueError(f"{path} is corrupt: {err}") from None


def read_artifact(folder: str, json_name: str, tensors_name: str, fmt: str) -> tuple[dict, dict[str, torch.Tensor]]:
    """(document, tensors) of an artifact folder."""
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"folder not found: {folder}")
    doc = read_json(os.path.join(folder, json_name), fmt)
    return doc, read_tensors(os.path.join(folder, tensors_name))


def write_artifact(folder: str, json_name: str, tensors_name: str, doc: dict, tensors: dict[str, torch.Tensor]) -> None:
    """Write the pair; `doc` gets its ``format`` tag from the caller."""
    os.makedirs(folder, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, os.path.join(folder, tensors_name))
    with open(os.path.join(folder, json_name), "w") as f:
        json.dump(doc, f, indent=2)


def save_module(model: torch.nn.Module, folder: str, stem: str, fmt: str, config, meta: dict) -> None:
    """``stem.json`` (format, the config dataclass, meta) + ``stem.safetensors`` (the weights)."""
    from dataclasses import asdict

    write_artifact(folder, f"{stem}.json", f"{stem}.safetensors", {"format": fmt, "config": asdict(config), "meta": meta},
                   model.state_dict())


def load_module(folder: str, stem: str, fmt: str, build, what: str, device="cpu"):
    """(model, meta) of a :func:`save_module` artifact; `build(config_dict)` makes the empty model."""
    doc, state = read_artifact(folder, f"{stem}.json", f"{stem}.safetensors", fmt)
    model = build(doc["config"])
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(f"{what} in {folder} does not match its config: {err}") from None
    return model.to(device).eval(), doc["meta"]
