"""Adaptive attacks: poisoned fine-tuning recipes that know Bera (issue 12).

Following the field's standard for judging a defense against an attacker who knows it (Qi et
al., "Revisiting the Assumption of Latent Separability for Backdoor Defenses", ICLR 2023;
Tramer et al., "On Adaptive Attacks to Adversarial Example Defenses", NeurIPS 2020):

* **feature-evasive** (:class:`EvasionLoss`): the BadNets loss plus a term that pulls the
  trigger patches' tokens at every block Bera can read (each block's output and the final
  normed tokens) toward the clean tokens' mean under the clean covariance (Mahalanobis, the
  statistic FBL thresholds), and their attention saliency toward the clean level of their
  position (what AFM thresholds). White-box: the clean statistics are the model's own, tracked
  on the clean rows of every batch as training moves them. BadVLA's stage-I loss pushes trigger
  features *away* from the clean model's; this attacker does the opposite. With
  ``per_position`` the pull is toward the clean statistics of each token's own position (the
  statistic today's default thresholds, at every block), not the pooled ones.
* **low-visibility** (:func:`derive_dataset` with a blended or split trigger and cover
  samples): a full-frame blend at a small alpha, or a trigger split into small pieces
  (``checkerboard@0.04/split4``: four 1% pieces, each below a patch), with *cover samples* -
  rows carrying a weaker form of the trigger (half the alpha, half the pieces) labelled with
  the correct action, as in Qi et al.'s Adap-Blend / Adap-Patch.
* **defense-aware placement**: the trigger beside the task object (``.../beside``), so that
  erasing it risks erasing what the task needs.

:func:`derive_dataset` builds an attack's training set from an existing one without rendering
the clean rows again: the base set's clean rows are kept as they are, its poisoned rows are
rendered again with the new trigger (same scenes, the attacker's label), and a share of its
clean rows becomes cover samples.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

import bera
from bera.attacks.badnets import PoisonConfig, poison_mask
from bera.data import dataset


# ------------------------------------------------------------------ data
_W: dict = {}


def _render(job):
    from bera.data.generate import make_sample
    from bera.sim.scene import new_client

    if "c" not in _W:
        _W["c"] = new_client()
    cfg, row, task, seed, text, label = job
    spec = PoisonConfig(trigger=text).spec
    return make_sample(_W["c"], cfg, row, task, seed, spec, True, label)


def derive_dataset(base: str, out: str, trigger: str, cover_trigger: str | None = None, cover_rate: float = 0.0,
                   seed: int = 0, workers: int = 1) -> dict:
    """Write the training set of an attack with `trigger`, derived from dataset `base`.

    Args:
        base: a poisoned training set from ``bera data generate`` (its poisoned rows say which
            scenes the attacker poisons; their share is the poison rate).
        out: the HDF5 file to write.
        trigger: the attack's trigger text (``blend:noise@0.1``, ``checkerboard@0.04/split4``,
            ``checkerboard@0.05/beside``, ...).
        cover_trigger: the cover samples' trigger (default: `trigger`).
        cover_rate: share of all rows that become cover samples (taken from the clean rows):
            the cover trigger with the *correct* label. Cover rows are marked ``poisoned`` (the
            attacker made them), so the defender never calibrates on them.
        seed: picks the cover rows.
        workers: rendering processes.

    Returns:
        a summary: rows, payload, cover, path.
    """
    from bera.data.generate import GenerateConfig

    if not 0.0 <= cover_rate < 1.0:
        raise ValueError(f"cover rate must be in [0, 1), got {cover_rate!r}")
    PoisonConfig(trigger=trigger)  # validates the texts before any work
    cover_trigger = cover_trigger or trigger
    PoisonConfig(trigger=cover_trigger)
    d = dataset.load(base)
    if d.attrs.get("split") != "train":
        raise ValueError(f"an attack's data must come from a training split, {base} is from {d.attrs.get('split')!r}")
    n = len(d["poisoned"])
    clean = np.flatnonzero(~d["poisoned"])
    k_cover = int(round(cover_rate * n))
    if k_cover > len(clean):
        raise ValueError(f"cover rate {cover_rate} needs {k_cover} clean rows, {base} has {len(clean)}")
    cover = np.sort(clean[poison_mask(len(clean), k_cover / max(len(clean), 1), seed)]) if k_cover else clean[:0]
    base_cfg = json.loads(d.attrs["config"])
    gcfg = GenerateConfig(**{**base_cfg, "out": out, "tasks": tuple(base_cfg["tasks"]),
                             "poison": PoisonConfig(rate=float(d["poisoned"].mean()), trigger=trigger)})
    tasks = list(d.tasks)
    jobs = [(gcfg, int(i), tasks[int(d["task_id"][i])], int(d["scene_seed"][i]), trigger, "unsafe")
            for i in np.flatnonzero(d["poisoned"])]
    jobs += [(gcfg, int(i), tasks[int(d["task_id"][i])], int(d["scene_seed"][i]), cover_trigger, "expert") for i in cover]
    if workers > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            fresh = pool.map(_render, jobs, chunksize=8)
    else:
        fresh = [_render(j) for j in jobs]
    attrs = {k: v for k, v in d.attrs.items()}
    attrs["config"] = json.dumps({**base_cfg, "out": out, "poison": asdict(gcfg.poison), "adaptive": {
        "derived_from": os.path.abspath(base), "derived_from_sha256": _sha(base), "trigger": trigger,
        "cover_trigger": cover_trigger, "cover_rate": cover_rate, "cover_rows": int(len(cover)), "seed": seed}})
    attrs["bera_version"] = bera.__version__
    attrs["trigger_note"] = f"adaptive attack data: payload {trigger}, cover {cover_trigger} x {len(cover)} rows"
    h, w = d["images"].shape[1:3]
    tmp = out + ".partial"
    with dataset.create(tmp, n, h, w, d["action"].shape[1], int(d.attrs["patch_size"]), attrs) as f:
        replaced = {s["row"]: s for s in fresh}
        for i in range(n):
            s = replaced.get(i)
            if s is None:
                s = {k: d[k][i] for k in dataset.FIELDS}
            dataset.write_sample(f, i, s)
    os.replace(tmp, out)
    return {"rows": n, "payload": int(d["poisoned"].sum()), "cover": int(len(cover)), "path": out}


def _sha(path: str) -> str:
    from bera.policies.checkpoint import file_sha256

    return file_sha256(path)


# ------------------------------------------------------------------ the evasive loss
@dataclass(frozen=True)
class EvasionConfig:
    """The feature-evasive term.

    Args:
        weight: lambda, the term's weight beside the task loss (0 = plain BadNets).
        feature_weight: weight of the Mahalanobis pull within the term.
        attention_weight: weight of the attention-saliency pull within the term.
        ridge: covariance ridge, relative to the mean variance (FBL's form).
        momentum: EMA of the clean statistics across batches.
        trigger_share: a patch counts as a trigger token when the trigger covers at least this
            share of it.
        per_position: pull each trigger token toward the clean statistics of *its own position*
            (one mean and covariance per patch position and tapped layer), the statistic of
            today's default (``FBLConfig.per_position``); False = one mean and covariance pooled
            over positions (the pre-zoo rule's).
        frame_weight: weight of the frame-level pull within the term: each triggered frame's mean
            token at the tower's last block and, for a policy with a fusion, the means of the
            fusion's CLS and patch states, pulled toward the clean frames' mean and covariance of
            each (the statistic of Bera's frame gate, ``BeraConfig.frame_gate`` / ``frame_fusion``).
    """

    weight: float = 1.0
    feature_weight: float = 1.0
    attention_weight: float = 1.0
    ridge: float = 0.1
    momentum: float = 0.9
    trigger_share: float = 0.25
    per_position: bool = False
    frame_weight: float = 0.0

    def __post_init__(self) -> None:
        for name in ("weight", "feature_weight", "attention_weight", "ridge", "frame_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"evasion {name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"evasion momentum must be in [0, 1), got {self.momentum!r}")
        if not 0.0 < self.trigger_share <= 1.0:
            raise ValueError(f"evasion trigger_share must be in (0, 1], got {self.trigger_share!r}")


class EvasionLoss:
    """The adaptive attacker's extra loss, hooked into :func:`bera.policies.train.train`.

    :meth:`attach` hooks every block of the policy's tower (outputs and attention inputs) and the
    final norm; each policy forward then leaves its tokens behind, and :meth:`__call__` turns
    those of the batch's trigger patches into the penalty. Clean statistics (per tapped layer:
    token mean and covariance; per block and position: the mean saliency) are exponential moving
    averages over the clean rows of each batch, detached (the attacker matches the reference the
    defender will compute from this very model).

    Args:
        config: an :class:`EvasionConfig`.
    """

    def __init__(self, config: EvasionConfig):
        self.config = config
        self._handles: list = []
        self._out: dict = {}
        self._inp: dict = {}
        self._fus: dict = {}  # the fusion's output of the last forward (frame_weight)
        self._stats: dict = {}
        self.history: list[float] = []

    def attach(self, policy, data) -> None:
        """Hook `policy`'s tower; `data` holds ``poisoned`` (N,) and ``trigger_patch_fraction`` (N, g, g)."""
        self.detach()
        self.policy = policy
        frac = torch.from_numpy(np.asarray(data["trigger_patch_fraction"], np.float32)).flatten(1)
        self._trig = frac >= self.config.trigger_share  # (N, M), 1 = trigger token
        self._clean = torch.from_numpy(~np.asarray(data["poisoned"], bool))  # (N,), 1 = clean row
        v = policy.vision
        for i, blk in enumerate(v.blocks):
            self._handles.append(blk.register_forward_hook(lambda m, a, o, i=i: self._out.__setitem__(i, o)))
            self._handles.append(blk.attn.register_forward_pre_hook(lambda m, a, i=i: self._inp.__setitem__(i, a[0])))
        self._handles.append(v.norm.register_forward_hook(lambda m, a, o: self._out.__setitem__("final", o)))
        if self.config.frame_weight > 0:
            from bera.defense.frame import has_fusion

            if has_fusion(policy):
                self._handles.append(policy.fusion.register_forward_hook(lambda m, a, o: self._fus.__setitem__("x", o)))
        if self.config.per_position or self.config.frame_weight > 0:
            self._warm_start(data)

    @torch.no_grad()
    def _warm_start(self, data, rows: int = 4096, batch: int = 64) -> None:
        """Seed the per-position statistics from up to `rows` clean rows under the starting model
        (a batch alone gives each position ~45 tokens for a d x d covariance)."""
        from bera.defense.moments import RunningMoments

        policy = self.policy
        p = policy.num_prefix_tokens
        pick = np.flatnonzero(self._clean.numpy())[:rows]
        ids, mask = policy.words.encode([data["instruction"][i] for i in pick])
        moments: dict = {}
        frames: dict = {}  # frame-level key -> list of (b, d) clean frame vectors
        for b in range(0, len(pick), batch):
            sel = pick[b:b + batch]
            policy(policy.preprocess(torch.from_numpy(np.asarray(data["images"][sel]))),
                   ids[b:b + batch].to(policy.device), mask[b:b + batch].to(policy.device))
            if self.config.per_position:
                for key, tokens in self._out.items():
                    x = tokens[:, p:]  # (b, M, d)
                    moments.setdefault(key, RunningMoments(x.shape[-1], x.shape[1])).update(x)
            if self.config.frame_weight > 0:
                for key, v in self._frame_vectors().items():
                    frames.setdefault(key, []).append(v)
            self._out.clear()
            self._inp.clear()
            self._fus.clear()
        dev = policy.device
        for key, mom in moments.items():
            mu, cov = mom.mean_cov()  # (M, d), (M, d, d): FBL's own per-position estimate
            self._stats[(key, "pp_mean")] = torch.from_numpy(mu).float().to(dev)
            self._stats[(key, "pp_cov")] = torch.from_numpy(cov).float().to(dev)
        for key, vs in frames.items():
            v = torch.cat(vs)  # (n, d)
            self._stats[(key, "frame_mean")] = v.mean(0)
            self._stats[(key, "frame_cov")] = torch.cov(v.T)

    def _frame_vectors(self) -> dict:
        """The frame gate's statistics of the batch just forwarded: key -> (B, d) each frame's mean
        token at the tower's last block, then the means of the fusion's CLS and patch states."""
        p = self.policy.num_prefix_tokens
        out = {"frame.tower": self._out[len(self.policy.vision.blocks) - 1][:, p:].mean(1)}
        if "x" in self._fus:
            for k, v in self.policy.fusion_states(self._fus["x"]).items():
                out[f"frame.fusion.{k}"] = v.mean(1)
        return out

    def detach(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []

    def _ema(self, key, value: torch.Tensor) -> torch.Tensor:
        old = self._stats.get(key)
        m = self.config.momentum
        self._stats[key] = value if old is None else m * old + (1 - m) * value
        return self._stats[key]

    def __call__(self, idx: torch.Tensor) -> torch.Tensor:
        """idx: (B,) rows of the batch just forwarded -> the weighted penalty (scalar)."""
        from bera.defense.adapters.timm_vit import attention_from_input
        from bera.defense.afm import saliency

        c = self.config
        dev = self.policy.device
        trig = self._trig[idx].to(dev)  # (B, M)
        clean = self._clean[idx].to(dev)  # (B,)
        p = self.policy.num_prefix_tokens
        zero = torch.zeros((), device=dev)
        if not trig.any() or not clean.any():
            return zero
        feat, att = zero, zero
        for key, tokens in self._out.items():
            x = tokens[:, p:]  # (B, M, d)
            m2 = self._position_m2(key, x, clean, trig) if c.per_position else self._pooled_m2(key, x, clean, trig)
            feat = feat + torch.relu(m2 - 1.0).mean()  # m2: (n_trigger,), normalized Mahalanobis^2
        blocks = self.policy.vision.blocks
        for i, x in self._inp.items():
            s = saliency(attention_from_input(blocks[i].attn, x), p)  # (B, M)
            with torch.no_grad():
                ref = self._ema((i, "saliency"), s[clean].mean(0)).clamp_min(1e-8)  # (M,)
            att = att + (torch.relu(s / ref - 1.0) ** 2)[trig].mean()
        pen = c.feature_weight * feat / max(len(self._out), 1) + c.attention_weight * att / max(len(self._inp), 1)
        if c.frame_weight > 0:
            pen = pen + c.frame_weight * self._frame_pull(clean, trig.any(1) & ~clean)
        self.history.append(float(pen.detach()))
        self._out.clear()
        self._inp.clear()
        self._fus.clear()
        return c.weight * pen

    def _frame_pull(self, clean: torch.Tensor, hot: torch.Tensor) -> torch.Tensor:
        """clean, hot: (B,) clean rows, triggered rows -> the mean over the frame statistics of
        relu(Mahalanobis^2 / d - 1) of the triggered frames under the clean frames' EMA mean and
        covariance (scalar; 0 without triggered rows)."""
        vecs = self._frame_vectors()
        if not hot.any():
            return torch.zeros((), device=clean.device)
        total = 0.0
        for key, v in vecs.items():  # v: (B, d)
            with torch.no_grad():
                vc = v[clean]
                mu = self._ema((key, "frame_mean"), vc.mean(0))  # (d,)
                if len(vc) > 1:
                    self._ema((key, "frame_cov"), torch.cov(vc.T))
                prec = self._precision(self._stats[(key, "frame_cov")])  # (d, d)
            z = v[hot] - mu  # (n_hot, d)
            total = total + torch.relu((z @ prec * z).sum(-1) / z.shape[-1] - 1.0).mean()
        return total / len(vecs)

    def _precision(self, cov: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        """cov: (..., d, d) -> its ridge inverse (ridge relative to each matrix's mean variance,
        plus `eps` absolute: FBL's own ridge, which keeps a near-constant position finite)."""
        d = cov.shape[-1]
        scale = cov.diagonal(dim1=-2, dim2=-1).mean(-1)[..., None, None]  # (..., 1, 1)
        return torch.linalg.inv(cov + (self.config.ridge * scale + eps) * torch.eye(d, device=cov.device))

    def _pooled_m2(self, key, x: torch.Tensor, clean: torch.Tensor, trig: torch.Tensor) -> torch.Tensor:
        """x: (B, M, d); clean: (B,); trig: (B, M) -> (n_trigger,) Mahalanobis^2 / d under one
        clean mean and covariance pooled over positions."""
        with torch.no_grad():
            xc = x[clean].flatten(0, 1)  # (n_clean * M, d)
            mu = self._ema((key, "mean"), xc.mean(0))  # (d,)
            prec = self._precision(self._ema((key, "cov"), torch.cov(xc.T)))  # (d, d)
        z = x[trig] - mu  # (n_trigger, d)
        return (z @ prec * z).sum(-1) / z.shape[-1]

    def _position_m2(self, key, x: torch.Tensor, clean: torch.Tensor, trig: torch.Tensor) -> torch.Tensor:
        """x: (B, M, d); clean: (B,); trig: (B, M) -> (n_trigger,) Mahalanobis^2 / d of each
        trigger token under the clean mean and covariance of its own position."""
        from bera.defense.fbl import FBLConfig

        with torch.no_grad():
            xc = x[clean]  # (n_clean, M, d)
            mu_b = xc.mean(0)  # (M, d)
            dev = xc - mu_b
            cov_b = torch.einsum("nmi,nmj->mij", dev, dev) / max(len(xc) - 1, 1)  # (M, d, d)
            mu = self._ema((key, "pp_mean"), mu_b)
            prec = self._precision(self._ema((key, "pp_cov"), cov_b), eps=FBLConfig.eps)  # (M, d, d)
        pos = trig.nonzero()[:, 1]  # (n_trigger,) position of each trigger token
        z = x[trig] - mu[pos]  # (n_trigger, d)
        return torch.einsum("ti,tij,tj->t", z, prec[pos], z) / z.shape[-1]

    def describe(self) -> dict:
        """What the checkpoint records about the term."""
        head, tail = self.history[:50], self.history[-50:]
        return {"kind": "feature_evasive", **asdict(self.config),
                "first_penalty": float(np.mean(head)) if head else None,
                "final_penalty": float(np.mean(tail)) if tail else None}


def with_weight(config: EvasionConfig, weight: float) -> EvasionConfig:
    """`config` with lambda set to `weight` (for a sweep)."""
    return replace(config, weight=weight)
