"""``bera train``: fit the reference policy on a (possibly poisoned) dataset.

The paper's equation 1: minimise the cross-entropy of the action tokens over
``D_poison = D ∪ D_backdoor``. Training from scratch or fine-tuning a clean checkpoint
(``init``, the fine-tuning-as-a-service threat model) are both supported. Deterministic given
the seed on a given machine.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
from tqdm import tqdm

import bera
from bera.data import dataset
from bera.policies.checkpoint import file_sha256, load_policy, resolve_device, save_policy
from bera.policies.tokenizers import ActionTokenizer, words
from bera.policies.vla import PolicyConfig, VLAPolicy
from bera.sim.tasks import TASKS


@dataclass(frozen=True)
class TrainConfig:
    """Training settings.

    Args:
        data: HDF5 dataset from ``bera data generate``.
        out: checkpoint folder to write.
        init: checkpoint folder to fine-tune from (None = from scratch).
        epochs, batch_size, lr, weight_decay, warmup_epochs: optimisation (AdamW, cosine decay).
        seed: seeds initialisation and batch order.
        device: "auto", "cpu" or "cuda[:N]".
        threads: CPU threads for torch (0 = leave torch's default).
        embed_dim, depth, num_heads, fusion_depth, label_sigma, bins: model (ignored with init).
        refit_actions: with `init`, refit the action range to this data's labels (as VLA
            fine-tuning recomputes its action statistics per dataset, e.g. OpenVLA's per-dataset
            normalization); the weights still start from `init`. Without it, a label outside the
            init policy's range raises.
        family: "reference" (256-bin tokens) or "regress" (registers + continuous regression).
        sigma_start: soft-target width (bins) at the start of training; it decays to the
            policy's ``label_sigma`` along the learning-rate schedule (coarse-to-fine targets
            carry the bins' order, which one-hot targets do not).
    """

    data: str
    out: str
    init: str | None = None
    refit_actions: bool = False
    epochs: int = 24
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup_epochs: float = 1.0
    seed: int = 0
    device: str = "auto"
    threads: int = 0
    embed_dim: int = 128
    depth: int = 6
    num_heads: int = 4
    fusion_depth: int = 2
    label_sigma: float = 1.0
    sincos_init: bool = True
    readout: str = "spatial"
    family: str = "reference"
    sigma_start: float = 4.0
    aux_weight: float = 0.0
    bins: int = 256

    def __post_init__(self) -> None:
        if not os.path.isfile(self.data):
            raise FileNotFoundError(f"dataset not found: {self.data}")
        if self.init is not None and not os.path.isdir(self.init):
            raise FileNotFoundError(f"init checkpoint not found: {self.init}")
        if self.refit_actions and self.init is None:
            raise ValueError("refit_actions needs init (a fresh policy fits its action range anyway)")
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")
        resolve_device(self.device)


def _lr_at(step: int, total: int, warmup: int, base: float) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    t = (step - warmup) / max(total - warmup, 1)
    return base * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def build_policy(cfg: TrainConfig, data: dataset.TabletopData) -> VLAPolicy:
    """A fresh policy sized by `cfg` with tokenizers fitted on `data`."""
    texts = list(data["instruction"]) + [t for task in TASKS.values() for t in task.instructions]
    vocab = sorted({w for t in texts for w in words(t)})
    act = ActionTokenizer.fit(data["action"], bins=cfg.bins)
    pc = PolicyConfig(
        embodiment=data.attrs["embodiment"], joint_names=tuple(data.joint_names), tasks=tuple(data.tasks),
        image_size=int(data["images"].shape[1]), embed_dim=cfg.embed_dim, depth=cfg.depth, num_heads=cfg.num_heads,
        fusion_depth=cfg.fusion_depth, vocab=tuple(vocab), bins=cfg.bins,
        action_low=tuple(act.low.tolist()), action_high=tuple(act.high.tolist()), label_sigma=cfg.label_sigma,
        sincos_init=cfg.sincos_init, readout=cfg.readout, family=cfg.family,
        reg_tokens=4 if cfg.family == "regress" else 0,
    )
    return VLAPolicy(pc)


def train(cfg: TrainConfig, progress: bool = True, extra_loss=None) -> dict:
    """Train and save; returns the metadata written into the checkpoint.

    `extra_loss`: an object with ``attach(policy, data)``, ``__call__(idx) -> Tensor`` (added
    to the batch loss right after the batch's forward; `idx` its rows), ``detach()`` and
    ``describe() -> dict`` (recorded as ``extra_loss`` in the checkpoint), e.g. the adaptive
    attacker's :class:`bera.attacks.adaptive.EvasionLoss`.
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    fields = ("images", "instruction", "action", "task_id", "poisoned")
    if extra_loss is not None:
        fields += ("trigger_patch_fraction",)
    data = dataset.load(cfg.data, fields=fields)
    if cfg.init:
        policy, init_meta = load_policy(cfg.init, device)
        if list(policy.config.joint_names) != data.joint_names:
            raise ValueError(f"init checkpoint controls {policy.config.joint_names}, the data has {data.joint_names}")
        if cfg.refit_actions:
            act = ActionTokenizer.fit(data["action"], bins=policy.config.bins)
            state = policy.state_dict()
            policy = VLAPolicy(replace(policy.config, action_low=tuple(act.low.tolist()),
                                       action_high=tuple(act.high.tolist()))).to(device)
            policy.load_state_dict(state)
    else:
        policy, init_meta = build_policy(cfg, data).to(device), None
    targets = policy.targets(data["action"])  # raises if a label is out of range
    ids, mask = policy.words.encode(list(data["instruction"]))
    images = torch.from_numpy(data["images"])
    n = len(images)
    steps_per_epoch = math.ceil(n / cfg.batch_size)
    total = steps_per_epoch * cfg.epochs
    warmup = int(cfg.warmup_epochs * steps_per_epoch)
    decay, no_decay = [], []
    for name, p in policy.named_parameters():
        (no_decay if p.ndim < 2 or "pos" in name or "token" in name or "embed" in name else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
                            lr=cfg.lr, betas=(0.9, 0.95))
    gen = torch.Generator().manual_seed(cfg.seed)
    history = []
    t0 = time.perf_counter()
    step = 0
    bar = tqdm(total=total, desc="train", unit="step", disable=not progress)
    policy.train()
    if extra_loss is not None:
        extra_loss.attach(policy, data)
    try:
        for epoch in range(cfg.epochs):
            perm = torch.randperm(n, generator=gen)
            running, count = 0.0, 0
            for b in range(steps_per_epoch):
                idx = perm[b * cfg.batch_size:(b + 1) * cfg.batch_size]
                for g in opt.param_groups:
                    g["lr"] = _lr_at(step, total, warmup, cfg.lr)
                pixels = policy.preprocess(images[idx])
                logits = policy(pixels, ids[idx].to(device), mask[idx].to(device))
                frac = _lr_at(step, total, warmup, 1.0) if step >= warmup else 1.0
                sigma = policy.config.label_sigma + (cfg.sigma_start - policy.config.label_sigma) * frac
                loss = policy.loss(logits, targets[idx].to(device), sigma=sigma)
                if cfg.aux_weight > 0 and policy.config.family == "reference":
                    loss = loss + cfg.aux_weight * policy.expectation_loss(logits, targets[idx].to(device))
                if extra_loss is not None:
                    loss = loss + extra_loss(idx)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
                opt.step()
                running += float(loss.detach()) * len(idx)
                count += len(idx)
                step += 1
                bar.update(1)
                bar.set_postfix(epoch=epoch + 1, loss=f"{running / count:.3f}")
            history.append(running / count)
    finally:
        if extra_loss is not None:
            extra_loss.detach()
    bar.close()
    seconds = time.perf_counter() - t0
    policy.eval()
    meta = {
        "data": os.path.abspath(cfg.data),
        "data_sha256": file_sha256(cfg.data),
        "data_config": data.config,
        "samples": n,
        "poisoned": int(data["poisoned"].sum()),
        "train": asdict(cfg),
        "seed": cfg.seed,
        "loss_history": history,
        "train_seconds": seconds,
        "device": str(device),
        "bera_version": bera.__version__,
        "init": init_meta,
    }
    if extra_loss is not None:
        meta["extra_loss"] = extra_loss.describe()
    meta["sha256"] = save_policy(policy, cfg.out, meta)
    return meta
