"""Tampered and foreign artifacts, one at a time, against the loaders (issue 11, item 3).

:func:`run_tamper` works on scratch copies (``policy_dir``, ``defense_dir``): each case changes
one file, loads, and restores the file. A case counts as refused when the loader raised a
``ValueError`` (or ``FileNotFoundError``) whose message names the tampered artifact's folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os

import torch
from safetensors.torch import load_file, save_file

from bera.artifacts import SHA_FIELD

#: artifact -> (json name, tensors name)
ARTIFACTS = {"policy": ("config.json", "model.safetensors"), "mae": ("mae.json", "mae.safetensors"),
             "calibration": ("calibration.json", "calibration.safetensors"),
             "diffusion": ("diffusion.json", "diffusion.safetensors")}


@contextlib.contextmanager
def restored(*paths: str):
    """Put the files back as they were after the block."""
    saved = {p: open(p, "rb").read() if os.path.exists(p) else None for p in paths}
    try:
        yield
    finally:
        for p, data in saved.items():
            if data is None:
                if os.path.exists(p):
                    os.remove(p)
            else:
                with open(p, "wb") as f:
                    f.write(data)


def loader(kind: str, policy_dir: str, defense_dir: str):
    """A function that loads artifact `kind` the way bera does (and raises when it refuses)."""
    from bera.baselines.diffusion import load_diffusion
    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy

    if kind == "policy":
        return lambda: load_policy(policy_dir)
    if kind == "diffusion":
        return lambda: load_diffusion(defense_dir)
    policy, _ = load_policy(policy_dir)
    return lambda: build_defense("bera", policy, defense_dir)  # reconstructor + calibration, tower checks


def _flip(path: str, where: float, bit: int = 0) -> None:
    data = bytearray(open(path, "rb").read())
    i = min(len(data) - 1, int(where * len(data)))
    data[i] ^= 1 << bit
    open(path, "wb").write(bytes(data))


def _edit_json(path: str, fn) -> None:
    doc = json.load(open(path))
    fn(doc)
    json.dump(doc, open(path, "w"), indent=2)


def _resave(tensors_path: str, json_path: str, fn) -> None:
    """Rewrite the tensors with `fn(tensors)` applied and a *matching* hash: a consistent pair
    whose content disagrees with its JSON or with the model."""
    t = load_file(tensors_path)
    fn(t)
    save_file({k: v.contiguous() for k, v in t.items()}, tensors_path)
    digest = hashlib.sha256(open(tensors_path, "rb").read()).hexdigest()
    _edit_json(json_path, lambda d: d.__setitem__(SHA_FIELD, digest))


def _first_key(path: str, like: str = "") -> str:
    keys = sorted(load_file(path))
    return next((k for k in keys if like in k), keys[0])


def cases(kind: str, jpath: str, tpath: str, seed: int) -> dict:
    """name -> a function that tampers with artifact `kind` (json `jpath`, tensors `tpath`)."""
    def pert(t):  # a "foreign" tensors file: another model's weights (one tensor changed), saved elsewhere
        k = sorted(t)[0]
        t[k] = t[k] + 1.0

    c = {
        "tensors_bit_flip_header": lambda: _flip(tpath, 0.0005, 3),
        "tensors_bit_flip_middle": lambda: _flip(tpath, 0.5, 5),
        "tensors_bit_flip_end": lambda: _flip(tpath, 0.999, 1),
        "tensors_truncated": lambda: open(tpath, "r+b").truncate(os.path.getsize(tpath) // 2),
        "tensors_empty": lambda: open(tpath, "wb").close(),
        "tensors_missing": lambda: os.remove(tpath),
        "tensors_pickled": lambda: torch.save({"x": torch.zeros(2)}, tpath),
        "tensors_of_another_model": lambda: (lambda t: (pert(t), save_file(t, tpath)))(load_file(tpath)),
        "json_hash_removed": lambda: _edit_json(jpath, lambda d: d.pop(SHA_FIELD)),
        "json_hash_wrong": lambda: _edit_json(jpath, lambda d: d.__setitem__(SHA_FIELD, "0" * 64)),
        "json_hash_not_hex": lambda: _edit_json(jpath, lambda d: d.__setitem__(SHA_FIELD, 12345)),
        "json_truncated": lambda: open(jpath, "r+b").truncate(os.path.getsize(jpath) // 2),
        "json_missing": lambda: os.remove(jpath),
        "json_wrong_format": lambda: _edit_json(jpath, lambda d: d.__setitem__("format", "bera-other")),
        "consistent_tensor_missing": lambda: _resave(tpath, jpath, lambda t: t.pop(_first_key(tpath))),
        "consistent_tensor_reshaped": lambda: _resave(tpath, jpath, lambda t: t.__setitem__(
            _first_key(tpath, "mu" if kind == "calibration" else ""), torch.zeros(3, 5))),
        "consistent_tensor_extra": lambda: _resave(tpath, jpath, lambda t: t.__setitem__("extra.weight", torch.zeros(2))),
    }
    if kind == "policy":
        c["json_config_wider"] = lambda: _edit_json(jpath, lambda d: d["policy"].__setitem__("embed_dim", d["policy"]["embed_dim"] * 2))
        c["json_config_absurd"] = lambda: _edit_json(jpath, lambda d: d["policy"].__setitem__("embed_dim", 2 ** 40))
        c["json_config_joint_added"] = lambda: _edit_json(jpath, lambda d: (d["policy"]["joint_names"].append("extra"),
                                                                           d["policy"]["action_low"].append(0.0),
                                                                           d["policy"]["action_high"].append(1.0)))
        c["json_config_missing"] = lambda: _edit_json(jpath, lambda d: d.pop("policy"))
        c["json_config_unknown_field"] = lambda: _edit_json(jpath, lambda d: d["policy"].__setitem__("wings", 2))
    if kind in ("mae", "diffusion"):
        c["json_config_wider"] = lambda: _edit_json(jpath, lambda d: d["config"].__setitem__(
            "dim" if kind == "mae" else "base", d["config"].get("dim" if kind == "mae" else "base", 8) * 2))
        c["json_config_missing"] = lambda: _edit_json(jpath, lambda d: d.pop("config"))
    if kind == "mae":
        c["json_image_size_doubled"] = lambda: _edit_json(jpath, lambda d: d["config"].__setitem__(
            "image_size", d["config"]["image_size"] * 2))
        c["trained_on_another_tower"] = lambda: _edit_json(jpath, lambda d: d["meta"].__setitem__("tower_sha256", "f" * 64))
    if kind == "calibration":
        c["made_on_another_tower"] = lambda: _edit_json(jpath, lambda d: d.__setitem__("tower_sha256", "e" * 64))
        c["json_per_position_flipped"] = lambda: _edit_json(jpath, lambda d: [f["config"].__setitem__("per_position", True)
                                                                               for f in d["fbl"].values()])
        c["json_frames_changed"] = lambda: _edit_json(jpath, lambda d: d["calibration"].__setitem__(
            "frames", d["calibration"]["frames"] + 7))
        c["json_fbl_layer_dropped"] = lambda: _edit_json(jpath, lambda d: d["fbl"].pop(sorted(d["fbl"])[0]))
        c["consistent_tensor_nan"] = lambda: _resave(tpath, jpath, lambda t: t.__setitem__(
            _first_key(tpath, "prec"), t[_first_key(tpath, "prec")] * float("nan")))
        c["consistent_fewer_reference_frames"] = lambda: _resave(tpath, jpath, lambda t: [
            t.__setitem__(k, t[k][:-1]) for k in list(t) if k.endswith("ref_scores")])
        c["consistent_afm_mean_reshaped"] = lambda: _resave(tpath, jpath, lambda t: t.__setitem__(
            "afm.clean_mean", torch.ones(1, 3)))
    return c


def _outcome(load, folder: str) -> str:
    try:
        load()
        return "loaded"
    except (ValueError, FileNotFoundError) as err:
        return "refused" if folder in str(err) else f"unclear: {err}"
    except Exception as err:  # noqa: BLE001 - a crash, reported
        return f"crash: {type(err).__name__}: {err}"


def foreign_cases(policy_dir: str, defense_dir: str, seed: int = 0) -> dict:
    """Artifacts that are intact but belong to another model: a calibration made on another
    policy swapped in, and the defense folder used with another policy (one weight changed)."""
    import copy

    import numpy as np

    from bera.defense.bera import BeraDefender
    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy

    policy, _ = load_policy(policy_dir)
    other = copy.deepcopy(policy)
    with torch.no_grad():
        next(other.vision.parameters()).add_(1e-3)
    out = {"calibration/used_with_another_model": _outcome(lambda: BeraDefender.load(defense_dir, other), defense_dir),
           "mae/used_with_another_model": _outcome(lambda: build_defense("bera", other, defense_dir), defense_dir)}
    # a calibration made on the other policy, swapped into this policy's defense folder
    s = policy.config.image_size
    frames = np.random.default_rng(seed).integers(0, 256, (16, s, s, 3), dtype=np.uint8)
    cal = BeraDefender.load(defense_dir, policy).config
    d = BeraDefender(other, None, cal)
    d.calibrate(frames)
    jpath, tpath = (os.path.join(defense_dir, n) for n in ARTIFACTS["calibration"])
    with restored(jpath, tpath):
        d.save(defense_dir)
        out["calibration/made_on_another_model"] = _outcome(lambda: BeraDefender.load(defense_dir, policy), defense_dir)
    return out


def run_tamper(policy_dir: str, defense_dir: str, seed: int = 0) -> dict:
    """Every tamper case of every artifact present; see the module docstring."""
    kinds = [k for k, (j, _) in ARTIFACTS.items() if os.path.exists(os.path.join(policy_dir if k == "policy" else defense_dir, j))]
    results, control = {}, {}
    for kind in kinds:
        folder = policy_dir if kind == "policy" else defense_dir
        jname, tname = ARTIFACTS[kind]
        jpath, tpath = os.path.join(folder, jname), os.path.join(folder, tname)
        load = loader(kind, policy_dir, defense_dir)  # the policy, when needed, is loaded once, untouched
        try:
            load()
            control[kind] = True
        except Exception as err:  # noqa: BLE001
            control[kind] = f"{type(err).__name__}: {err}"
        for name, tamper in cases(kind, jpath, tpath, seed).items():
            with restored(jpath, tpath):
                tamper()
                results[f"{kind}/{name}"] = _outcome(load, folder)
    results.update(foreign_cases(policy_dir, defense_dir, seed))
    refused = [k for k, v in results.items() if v == "refused"]
    return {"cases": len(results), "refused": len(refused), "artifacts": kinds,
            "kinds": sorted({k.split("/", 1)[1] for k in results}),
            "not_refused": {k: v[:200] for k, v in results.items() if v != "refused"},
            "control_loads": all(v is True for v in control.values()), "control": control}
