"""Reading and writing bera's artifacts: a JSON document beside a safetensors file.

Policies, reconstructors and calibrations all use this pair. Loading checks the JSON's
``format`` tag, refuses pickled files (``torch.save`` zips, raw pickles) before anything is
parsed, and turns a corrupt file into a ``ValueError`` naming it. Nothing is ever unpickled.

Integrity: the JSON carries ``tensors_sha256``, the SHA-256 of its safetensors file's bytes,
written by :func:`write_artifact` and checked by :func:`read_artifact`; a tensors file that does
not match (bit flips, truncation, the tensors of another artifact) is refused with a
``ValueError`` naming both files. An artifact **without** the field (written before the field
existed) is refused too, since nothing ties its two files together; after checking by other
means that the pair belongs together, :func:`add_tensors_sha256` stamps it (the tensors file is
left byte for byte as it is).
"""

from __future__ import annotations

import hashlib
import json
import os
import re

import torch
from safetensors.torch import load, save_file

#: the JSON field that ties a document to its tensors file
SHA_FIELD = "tensors_sha256"
_HEX64 = re.compile(r"[0-9a-f]{64}")


def refuse_pickles(path: str, head: bytes | None = None) -> None:
    """Raise unless `path` (or its first bytes `head`) starts like a safetensors file, not a pickle."""
    if head is None:
        with open(path, "rb") as f:
            head = f.read(16)
    head = head[:16]
    if len(head) >= 9 and head[8:9] == b"{":  # a safetensors header (its little-endian length may start with 0x80)
        return
    if head[:2] == b"PK" or head[:1] == b"\x80":
        raise ValueError(f"{path} is a pickled (torch.save) file; bera loads safetensors only and never unpickles")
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


def file_sha256(path: str) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _read_tensor_bytes(path: str) -> tuple[bytes, dict[str, torch.Tensor]]:
    """(raw bytes, tensors) of a safetensors file; pickles and corrupt files are refused."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"file missing: {path}")
    with open(path, "rb") as f:
        data = f.read()
    refuse_pickles(path, data)
    try:
        return data, load(data)
    except Exception as err:  # safetensors raises its own error types
        raise ValueError(f"{path} is corrupt: {err}") from None


def read_tensors(path: str) -> dict[str, torch.Tensor]:
    """Tensors of a safetensors file; pickles and corrupt files are refused (no hash check)."""
    return _read_tensor_bytes(path)[1]


def read_artifact(folder: str, json_name: str, tensors_name: str, fmt: str) -> tuple[dict, dict[str, torch.Tensor]]:
    """(document, tensors) of an artifact folder, the tensors checked against the document's
    ``tensors_sha256`` (refused, with a ``ValueError`` naming the files, when it is missing or
    does not match)."""
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"folder not found: {folder}")
    jpath, tpath = os.path.join(folder, json_name), os.path.join(folder, tensors_name)
    doc = read_json(jpath, fmt)
    data, tensors = _read_tensor_bytes(tpath)
    want = doc.get(SHA_FIELD)
    if want is None:
        raise ValueError(f"{jpath} has no {SHA_FIELD!r}, so nothing ties it to {tpath}; refused (an artifact written "
                         "before bera recorded the hash: check it, then bera.artifacts.add_tensors_sha256)")
    if not isinstance(want, str) or not _HEX64.fullmatch(want):
        raise ValueError(f"{jpath}: {SHA_FIELD} must be 64 lower-case hex digits, got {want!r}")
    got = hashlib.sha256(data).hexdigest()
    if got != want:
        raise ValueError(f"{tpath} does not match {jpath}: its SHA-256 is {got[:16]}..., the document records "
                         f"{want[:16]}...; refused (the tensors were changed, corrupted or come from another artifact)")
    return doc, tensors


def write_artifact(folder: str, json_name: str, tensors_name: str, doc: dict, tensors: dict[str, torch.Tensor]) -> None:
    """Write the pair; `doc` gets its ``format`` tag from the caller and ``tensors_sha256`` here."""
    os.makedirs(folder, exist_ok=True)
    tpath = os.path.join(folder, tensors_name)
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, tpath)
    doc = {**{k: v for k, v in doc.items() if k != SHA_FIELD}, SHA_FIELD: file_sha256(tpath)}
    with open(os.path.join(folder, json_name), "w") as f:
        json.dump(doc, f, indent=2)


def add_tensors_sha256(folder: str, json_name: str, tensors_name: str) -> str:
    """Stamp an artifact written before ``tensors_sha256`` existed; returns the hash.

    Only the JSON changes (the field is appended, the rest is rewritten as :func:`write_artifact`
    writes it); the tensors file is read, never written. Refuses a document that already carries
    a hash: re-stamping would bless a changed tensors file.
    """
    jpath, tpath = os.path.join(folder, json_name), os.path.join(folder, tensors_name)
    with open(jpath) as f:
        doc = json.load(f)
    if not isinstance(doc, dict):
        raise ValueError(f"{jpath} is not a JSON object")
    if SHA_FIELD in doc:
        raise ValueError(f"{jpath} already records {SHA_FIELD}; refusing to overwrite it")
    _read_tensor_bytes(tpath)  # refuses pickles and corrupt files
    doc[SHA_FIELD] = file_sha256(tpath)
    with open(jpath, "w") as f:
        json.dump(doc, f, indent=2)
    return doc[SHA_FIELD]


def save_module(model: torch.nn.Module, folder: str, stem: str, fmt: str, config, meta: dict) -> None:
    """``stem.json`` (format, the config dataclass, meta) + ``stem.safetensors`` (the weights)."""
    from dataclasses import asdict

    write_artifact(folder, f"{stem}.json", f"{stem}.safetensors", {"format": fmt, "config": asdict(config), "meta": meta},
                   model.state_dict())


def load_module(folder: str, stem: str, fmt: str, build, what: str, device="cpu"):
    """(model, meta) of a :func:`save_module` artifact; `build(config_dict)` makes the empty model."""
    doc, state = read_artifact(folder, f"{stem}.json", f"{stem}.safetensors", fmt)
    try:  # on the meta device first: a config edited to absurd sizes allocates nothing before it is refused
        with torch.device("meta"):
            expected = build(doc["config"]).state_dict()
    except (KeyError, TypeError, ValueError, AttributeError, ZeroDivisionError, RuntimeError) as err:
        raise ValueError(f"{what} in {folder}: {stem}.json has a bad 'config': {type(err).__name__}: {err}") from None
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise ValueError(f"{what} in {folder}: {stem}.json 'meta' must be an object, got {type(meta).__name__}")
    bad = sorted(set(expected) ^ set(state)) or [k for k, v in expected.items() if tuple(state[k].shape) != tuple(v.shape)]
    if bad:
        raise ValueError(f"{what} in {folder} does not match its config: tensors {bad[:5]} differ in name or shape")
    model = build(doc["config"])
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(f"{what} in {folder} does not match its config: {err}") from None
    return model.to(device).eval(), meta
