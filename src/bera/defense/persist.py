"""The Bera defender's calibration artifact: ``calibration.safetensors`` + ``calibration.json``.

Not in the Bera paper: the artifact format of ours. Tensors in safetensors, everything else in
JSON (never a pickle); a calibration is refused for any other vision tower (its fingerprint), and
its tensors are checked against its JSON and the tower's geometry (names, shapes, frame counts,
finite values) before anything is loaded. :meth:`bera.defense.bera.BeraDefender.save` and
:meth:`~bera.defense.bera.BeraDefender.load` call :func:`save` and :func:`load`.
"""

from __future__ import annotations

import os
from dataclasses import replace

import torch

import bera as _bera
from bera.artifacts import read_artifact, write_artifact
from bera.defense import alarm as _alarm
from bera.defense.afm import AFM
from bera.defense.calibrate import GLOBAL_SUFFIX
from bera.defense.config import BeraConfig
from bera.defense.erase import Reconstructor
from bera.defense.fbl import FBL
from bera.defense.frame import FrameGate
from bera.defense.probe import PROBE_OFF, Probe


def save(d, folder: str) -> None:
    """Calibration artifact: ``calibration.safetensors`` + ``calibration.json``."""
    d._check_ready()
    tensors, f_fbl = {}, {}
    for key, f in getattr(d, "_fbls", {str(d.fbl_layer): d.fbl}).items():
        t, fields = f.state(prefix=f"fbl.{key}")
        tensors.update(t)
        f_fbl[str(key)] = fields
    t_afm, f_afm = d.afm.state()
    doc = {"format": "bera-calibration", "bera_version": _bera.__version__, "config": d.config.to_dict(),
           "fbl": f_fbl, "afm": f_afm, "calibration": d.calibration, "tower_sha256": d.tap.fingerprint()}
    if d.alarm is not None:  # the counterfactual alarm (bera.defense.alarm)
        t_alarm, doc["alarm"] = d.alarm.state()
        t_afm = {**t_afm, **t_alarm}
    if d.frame is not None:  # the frame gate (bera.defense.frame)
        t_frame, doc["frame"] = d.frame.state()
        t_afm = {**t_afm, **t_frame}
    if getattr(d, "probe", None) is not None:  # the counterfactual probe (bera.defense.probe)
        t_probe, doc["probe"] = d.probe.state()
        t_afm = {**t_afm, **t_probe}
    elif d.config.probe:  # asked for, not fitted: why (a wrapped policy refuses it)
        doc["probe_note"] = getattr(d, "probe_note", None) or "not fitted"
    write_artifact(folder, "calibration.json", "calibration.safetensors", doc, {**tensors, **t_afm})


def load(cls, folder: str, policy, reconstructor: Reconstructor | None = None, config: BeraConfig | None = None,
         preprocess=None):
    """A `cls` (:class:`bera.defense.bera.BeraDefender`) for `policy` with the calibration in
    `folder`, made for `policy`'s vision tower (refused for any other tower).

    `config` may override the switches and rules (ablations); FBL's layer, eps and statistics
    type are fixed by the calibration.
    """
    doc, tensors = read_artifact(folder, "calibration.json", "calibration.safetensors", "bera-calibration")
    where = os.path.join(folder, "calibration.json")
    for k, kind in (("config", dict), ("fbl", dict), ("tower_sha256", str)):
        if not isinstance(doc.get(k), kind):
            raise ValueError(f"{where}: {k!r} is missing or not a {kind.__name__}")
    try:
        cfg = config or BeraConfig.from_dict(doc["config"])
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise ValueError(f"{where} has a bad 'config': {type(err).__name__}: {err}") from None
    try:
        d = cls(policy, reconstructor, cfg, preprocess)
    except ValueError as err:  # e.g. a layer the tower does not have
        raise ValueError(f"{where}: its config does not fit this model: {err}") from None
    if d.tap.fingerprint() != doc["tower_sha256"]:
        raise ValueError(f"calibration {folder} was made on a different vision tower "
                         f"({doc['tower_sha256'][:12]} != {d.tap.fingerprint()[:12]}); recalibrate for this model")
    check_calibration(where, doc, tensors, d.tap)
    cfg = d.config  # extra_layers "all" resolved for this tower
    key = stats_key(doc["fbl"], cfg.fbl.layer, cfg.fbl.per_position, folder)
    try:
        d.fbl = FBL.from_state(tensors, doc["fbl"][key], cfg.fbl, prefix=f"fbl.{key}")
        parts, keys = {}, {key: d.fbl}
        for extra in cfg.fbl.extra_layers:
            k = stats_key(doc["fbl"], extra, cfg.fbl.per_position, folder)
            parts[extra] = keys[k] = FBL.from_state(tensors, doc["fbl"][k], replace(cfg.fbl, layer=extra, extra_layers=()),
                                                    prefix=f"fbl.{k}")
        if parts:
            d.fbl.attach(parts)
        d._fbls = keys
        d.afm = AFM(cfg.afm, d.tap.num_layers)
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as err:
        raise ValueError(f"{where}: FBL / AFM state does not load: {type(err).__name__}: {err}") from None
    d.afm.clean_mean = tensors.get("afm.clean_mean")
    d.calibration = doc.get("calibration", {})
    d.alarm, d.alarm_note = _alarm.load_state(doc, tensors, where, getattr(getattr(policy, "config", None), "dof", None))
    if isinstance(doc.get("frame"), dict):
        try:
            d.frame = FrameGate.from_state(tensors, doc["frame"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{where}: the frame gate's state does not load: {type(err).__name__}: {err}") from None
    if "probe" in doc:
        d.probe = Probe.from_state(tensors, doc["probe"], where)
    d.probe_note = None if d.probe is not None else PROBE_OFF if not cfg.probe else doc.get(
        "probe_note", f"{where} has no probe statistics (a calibration made without probe)")
    if cfg.frame_gate and (d.frame is None or any(l not in d.frame.layers for l in d.frame_layers)):
        raise ValueError(f"{where} has no frame gate for blocks {list(d.frame_layers)} (a calibration made before it, "
                         "or for other blocks): recalibrate (bera calibrate) to use frame_gate")
    if cfg.frame_gate and cfg.frame_fusion is True and not d.frame.fusion_layers:
        raise ValueError(f"{where} has no fusion states in its frame gate (calibrated without instructions, or "
                         "before them): recalibrate (bera calibrate reads the instructions from the data) to use frame_fusion")
    return d


def stats_key(fbl_doc: dict, layer, per_position: bool, folder: str) -> str:
    """The calibration's key of FBL statistics at `layer` of the wanted type: ``"<layer>"``, or
    the global companion ``"<layer>/global"`` a per-position calibration stores at block 0 and the
    final layer."""
    for key in (str(layer), f"{layer}{GLOBAL_SUFFIX}"):
        fields = fbl_doc.get(key)
        if isinstance(fields, dict) and isinstance(fields.get("config"), dict) \
                and bool(fields["config"].get("per_position")) == bool(per_position):
            return key
    kind = "per-position" if per_position else "global"
    raise ValueError(f"calibration {folder} has no {kind} FBL statistics at layer {layer!r} (it has {sorted(fbl_doc)}); "
                     f"recalibrate")



def check_calibration(where: str, doc: dict, tensors: dict, tap) -> None:
    """Refuse a calibration whose tensors disagree with its JSON or with the tower's geometry
    (names, shapes, frame counts) or hold NaN / Inf; `where` names the JSON in the message."""
    m, depth = tap.grid[0] * tap.grid[1], tap.num_layers
    width = getattr(getattr(tap, "model", None), "embed_dim", None)
    if "afm.clean_mean" not in tensors:
        raise ValueError(f"{where}: the tensors lack afm.clean_mean (AFM's clean saliency); recalibrate")
    expected = {"afm.clean_mean"} | ({k for k in tensors if k.startswith("alarm.")} if "alarm" in doc else set())
    if "probe" in doc:  # the counterfactual probe (bera.defense.probe)
        if "probe.scale" not in tensors:
            raise ValueError(f"{where} lists the probe, but the tensors lack probe.scale")
        expected.add("probe.scale")
    frames = doc.get("calibration", {}).get("frames") if isinstance(doc.get("calibration"), dict) else None
    if isinstance(doc.get("frame"), dict):  # the frame gate (shapes checked by FrameGate.from_state)
        missing = sorted({"frame.mu", "frame.prec", "frame.oof"} - set(tensors))
        if missing:
            raise ValueError(f"{where} lists the frame gate, but the tensors lack {missing}")
        expected |= {"frame.mu", "frame.prec", "frame.oof"}
        gate_frames = doc["calibration"].get("gate_frames", frames) if frames is not None else None  # its own reference
        if gate_frames is not None and tensors["frame.oof"].shape[0] != gate_frames:
            raise ValueError(f"{where} records {gate_frames} frame gate frames, frame.oof holds {tensors['frame.oof'].shape[0]}")
    for layer, fields in doc["fbl"].items():
        pre = f"fbl.{layer}"
        names = {f"{pre}.{t}": t for t in ("mu", "prec", "ref_scores")}
        missing = sorted(set(names) - set(tensors))
        if missing:
            raise ValueError(f"{where} lists FBL layer {layer}, but the tensors lack {missing}")
        expected |= set(names)
        if isinstance(fields, dict) and fields.get("oof_scores") and f"{pre}.oof_scores" not in tensors:
            raise ValueError(f"{where} records out-of-fold scores for FBL layer {layer}, but the tensors lack {pre}.oof_scores")
        if f"{pre}.oof_scores" in tensors:  # out-of-fold scores (cross-fitted thresholds; absent in old calibrations)
            if tuple(tensors[f"{pre}.oof_scores"].shape) != tuple(tensors[f"{pre}.ref_scores"].shape):
                raise ValueError(f"{where}: {pre}.oof_scores has shape {tuple(tensors[f'{pre}.oof_scores'].shape)}, "
                                 f"not that of {pre}.ref_scores {tuple(tensors[f'{pre}.ref_scores'].shape)}")
            expected.add(f"{pre}.oof_scores")
        try:
            per_pos = bool(fields["config"]["per_position"])
        except (KeyError, TypeError) as err:
            raise ValueError(f"{where}: fbl.{layer} has no config.per_position ({type(err).__name__}: {err})") from None
        mu, prec, ref = (tensors[f"{pre}.{t}"] for t in ("mu", "prec", "ref_scores"))
        p = m if per_pos else 1
        if mu.ndim != 2 or mu.shape[0] != p or (width is not None and mu.shape[1] != width):
            raise ValueError(f"{where}: {pre}.mu has shape {tuple(mu.shape)}, the JSON (per_position={per_pos}) and the "
                             f"tower ({m} tokens of width {width}) need ({p}, {width or 'd'})")
        q = 1 if fields["config"].get("shared_cov") else p  # shared_cov: one pooled precision per block
        d = mu.shape[1]  # (q, d, d), or (q, d (d + 1) / 2) packed (moments.pack_precision) when q > 1
        if tuple(prec.shape) != (q, d, d) and not (q > 1 and tuple(prec.shape) == (q, d * (d + 1) // 2)):
            raise ValueError(f"{where}: {pre}.prec has shape {tuple(prec.shape)}, expected {(q, d, d)}"
                             + (f" or packed {(q, d * (d + 1) // 2)}" if q > 1 else ""))
        if ref.ndim != 2 or ref.shape[1] != m or ref.shape[0] < 1:
            raise ValueError(f"{where}: {pre}.ref_scores has shape {tuple(ref.shape)}, expected (frames, {m})")
        if frames is not None and ref.shape[0] != frames:
            raise ValueError(f"{where} records {frames} calibration frames, {pre}.ref_scores holds {ref.shape[0]}")
    if tuple(tensors["afm.clean_mean"].shape) != (depth, m):
        raise ValueError(f"{where}: afm.clean_mean has shape {tuple(tensors['afm.clean_mean'].shape)}, the tower needs "
                         f"({depth}, {m})")
    extra = sorted(set(tensors) - expected)
    if extra:
        raise ValueError(f"{where} does not describe the tensors {extra[:5]}")
    for k in sorted(expected):
        t = tensors[k]
        if not t.is_floating_point() or not torch.isfinite(t).all():
            raise ValueError(f"{where}: tensor {k} is not finite floating point")
