"""Preparing Bera from a downstream dataset: the reconstructor and the clean calibration.

The defender only ever sees clean downstream data: the dataset's clean rows (``poisoned`` is
False), i.e. the user's own success episodes. The calibration reference S_ref is a random
``share`` (paper: 20%) of them; the reconstructor trains on all of them.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from bera.data import dataset
from bera.defense.adapters import FINAL, make_tap
from bera.defense.bera import BeraConfig, BeraDefender
from bera.defense.erase import MAEConfig, MAETrainConfig, load_reconstructor, save_reconstructor, train_reconstructor


#: the fewest reference frames a share gives: the default's per-position statistics need 4 (each
#: out-of-fold statistic from at least 2 frames; BeraDefender.calibrate)
MIN_REFERENCE = 4


def clean_frames(path: str) -> np.ndarray:
    """(N, H, W, 3) uint8: the dataset's clean rows."""
    d = dataset.load(path, fields=("images", "poisoned"))
    rows = np.flatnonzero(~d["poisoned"])
    if len(rows) == 0:
        raise ValueError(f"{path} has no clean rows to calibrate or train on")
    return d["images"][rows]


def reference_frames(path: str, share: float = 0.2, seed: int = 0) -> np.ndarray:
    """S_ref: a random `share` of the dataset's clean rows, at least :data:`MIN_REFERENCE` of them
    (every clean row when there are fewer)."""
    return reference_set(path, share, seed)[0]


#: the paper's S_ref: about 0.2 of the clean success episodes
PAPER_SHARE = 0.2


def reference_set(path: str, share: float = PAPER_SHARE, seed: int = 0) -> tuple[np.ndarray, list[str]]:
    """S_ref as :func:`reference_frames` picks it, (N, H, W, 3) uint8, with its N instructions
    (the frame gate's fusion part, ``BeraConfig.frame_fusion``, is fitted on both)."""
    if not 0.0 < share <= 1.0:
        raise ValueError(f"reference share must be in (0, 1], got {share}")
    d = dataset.load(path, fields=("images", "instruction", "poisoned"))
    rows = np.flatnonzero(~d["poisoned"])
    if len(rows) == 0:
        raise ValueError(f"{path} has no clean rows to calibrate or train on")
    k = max(MIN_REFERENCE, int(round(share * len(rows))))
    pick = rows[np.sort(np.random.default_rng(seed).choice(len(rows), min(k, len(rows)), replace=False))]
    return d["images"][pick], [str(t) for t in d["instruction"][pick]]


@torch.no_grad()
def global_embeddings(policy, images: np.ndarray, batch_size: int = 128) -> torch.Tensor:
    """(N, d) the frozen encoder's global embedding e = f(x) (its final CLS token)."""
    tap = make_tap(policy)
    out = [tap.run(policy.preprocess(images[i:i + batch_size]), (FINAL,)).pooled.cpu() for i in range(0, len(images), batch_size)]
    return torch.cat(out)


def train_mae(policy, data: str, out_dir: str, epochs: int = 20, max_frames: int | None = None, seed: int = 0,
              device="cpu", progress: bool = True, shape: dict | None = None, init: str | None = None,
              lr: float | None = None) -> dict:
    """Train the reconstructor on the clean frames of `data`; writes ``out_dir/mae.*``.

    `shape`: :class:`MAEConfig` fields to override (``dim``, ``enc_depth``, ...), e.g. for tests.
    `init`: a folder with a reconstructor (``mae.*``) to fine-tune from, e.g. the one of the clean
    policy this policy was fine-tuned from; its shape is kept (`shape` must then be None).
    `lr`: peak learning rate (default: :class:`MAETrainConfig`'s).
    """
    frames = clean_frames(data)
    if max_frames is not None:
        frames = frames[:max_frames]
    e = global_embeddings(policy, frames)
    c = policy.config
    start = None
    if init is not None:
        if shape:
            raise ValueError(f"train_mae: init={init!r} keeps its reconstructor's shape; got shape={shape!r} too")
        start, _ = load_reconstructor(init)
        shape = {k: getattr(start.config, k) for k in ("dim", "enc_depth", "dec_depth", "heads")}
    cfg = MAEConfig(**{**(shape or {}), "image_size": c.image_size, "patch_size": c.patch_size, "global_dim": c.embed_dim})
    tcfg = MAETrainConfig(epochs=epochs, seed=seed, **({"lr": float(lr)} if lr is not None else {}))
    model, meta = train_reconstructor(frames, e, cfg, tcfg, device, progress, init=start)
    meta.update({"data": os.path.abspath(data), "tower_sha256": make_tap(policy).fingerprint(),
                 "init": os.path.abspath(init) if init else None, "lr": tcfg.lr})
    save_reconstructor(model, out_dir, meta)
    return meta


def with_reconstructor(policy, data: str, base_defense: str, out_dir: str, shape: dict | None = None, epochs: int = 20,
                       init: str | None = None, init_epochs: int = 3, init_lr: float = 3e-4) -> str:
    """A defense folder `out_dir`: `base_defense`'s calibration beside a reconstructor trained on
    `data`'s clean rows, of `shape` from scratch for `epochs` (:func:`train_mae`), or fine-tuned
    from `init`'s for `init_epochs` at `init_lr` (the defaults: the zoo suite's recipe,
    ``SuiteConfig.zoo_finetune_mae_epochs`` / ``zoo_finetune_lr``). The calibration does not read
    the reconstructor, so the two folders differ in it alone. Made once and kept: an `out_dir`
    that holds a reconstructor is reused."""
    import shutil

    if not os.path.exists(os.path.join(out_dir, "mae.json")):
        os.makedirs(out_dir, exist_ok=True)
        if init:
            train_mae(policy, data, out_dir, epochs=init_epochs, progress=False, init=init, lr=init_lr)
        else:
            train_mae(policy, data, out_dir, epochs=epochs, progress=False, shape=shape)
    for f in ("calibration.json", "calibration.safetensors"):
        if not os.path.exists(os.path.join(out_dir, f)):
            shutil.copy(os.path.join(base_defense, f), out_dir)
    return out_dir


def fold_in_frames(path: str, share: float = 1.0, seed: int = 0) -> tuple[np.ndarray, list[str]]:
    """Extra clean reference frames from a **training-split** dataset (e.g. rendered with
    ``bera data generate --poison-rate 0 --light-jitter --camera-jitter``), so that the
    calibration covers ordinary lighting and camera variation. Val / test data is refused:
    calibrating on evaluation scenes would leak them into the figures. (frames, instructions)."""
    split = dataset.load(path, fields=("poisoned",)).attrs.get("split")
    if split != "train":
        raise ValueError(f"fold-in data must come from the train split, {path} is from {split!r}")
    return reference_set(path, share, seed)


def calibrate(policy, data: str, out_dir: str, config: BeraConfig | None = None, share: float | None = None, seed: int = 0,
              reconstructor=None, fold_in: tuple[str, ...] = (), fold_in_share: float = 1.0,
              alarm_per_decoy: int | None = None, workers: int = 1, max_bytes: int | None = -1,
              gate_share: float | None = None) -> dict:
    """Calibrate Bera on S_ref from `data`; a `fold_in_share` of the clean rows of each `fold_in`
    dataset joins S_ref (see :func:`fold_in_frames`). With `alarm_per_decoy`, the counterfactual
    alarm is fitted too (:func:`bera.defense.alarm.calibrate_alarm`: the same reference rows and
    that many training scenes per reference decoy; needs `reconstructor`). Writes
    ``out_dir/calibration.*``. `max_bytes`: the calibration's memory budget
    (:meth:`bera.defense.bera.BeraDefender.calibrate`; -1: half the physical memory).
    `gate_share`: the frame gate is fitted on this share of `data`'s clean rows (its own
    reference, e.g. 1.0: every clean row) instead of S_ref; None: the config's ``frame_share``
    (None there too: on S_ref). `share`: S_ref's share of `data`'s clean rows; None: the config's
    ``fbl_share`` (None there too: the paper's 0.2)."""
    if isinstance(fold_in, str):
        fold_in = (fold_in,)
    d = BeraDefender(policy, reconstructor, config, None)  # None: the default rules (bera.defense.rules)
    share = (d.config.fbl_share or PAPER_SHARE) if share is None else share
    ref, instr = reference_set(data, share, seed)
    extra = [fold_in_frames(p, fold_in_share, seed) for p in fold_in]
    gate_share = d.config.frame_share if gate_share is None else gate_share
    gate = reference_set(data, gate_share, seed) if gate_share is not None else (None, None)
    summary = d.calibrate(np.concatenate([ref, *(x for x, _ in extra)]) if extra else ref, max_bytes=max_bytes,
                          instructions=instr + [t for _, ts in extra for t in ts], gate_reference=gate[0],
                          gate_instructions=gate[1])
    if extra:  # recorded in calibration.json
        summary["reference"] = {"path": os.path.abspath(data), "frames": int(len(ref))}
        summary["fold_in"] = [{"path": os.path.abspath(p), "frames": int(len(x)), "share": fold_in_share}
                              for p, (x, _) in zip(fold_in, extra)]
    if alarm_per_decoy:
        from bera.defense.alarm import calibrate_alarm

        if reconstructor is None and d.config.decoder:
            raise ValueError("fitting the alarm compares actions on original and purified frames: it needs the reconstructor")
        a = calibrate_alarm(d, data, per_decoy=alarm_per_decoy, share=share, seed=seed, workers=workers)
        summary["alarm"] = {"threshold": float(a.threshold), "per_decoy": int(alarm_per_decoy)}
    d.save(out_dir)
    return summary
