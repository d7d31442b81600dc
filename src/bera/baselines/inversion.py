"""Trigger inversion baselines: UNICORN (detection with abstention) and BTI-DBF(P) (unlearning).

* Wang et al., "UNICORN: A Unified Backdoor Trigger Inversion Framework", ICLR'23.
* Xu et al., "Towards Reliable and Efficient Backdoor Trigger Inversion via Decoupling Benign
  Features" (BTI-DBF), ICLR'24; the (P) variant purifies the model by fine-tuning.

Both invert a trigger on clean reference frames: a mask m and a pattern p such that
``x' = (1 - m) x + m p`` sends every clean input to one common action, far from its clean
action, with a small mask (L1). For an action policy "one common action" is the low spread of
the predicted goals across the batch.

* UNICORN here detects at test time: the inverted trigger is stamped onto the input; when the
  action barely moves, the input already behaves as triggered, and the policy abstains (returns
  the home pose: no motion, no success, no hazard). Departure: UNICORN's unified trigger space
  (feature-space transformations) is reduced to the pixel mask + pattern, and it has no test-time
  rule of its own; detection by consistency follows the paper's "score-based detection with
  abstention" baseline family. Knob: the abstention threshold, tuned on val clean frames.
* BTI-DBF(P) fine-tunes a copy of the policy on clean reference frames with the inverted trigger
  stamped (at random shifts) and their clean labels, unlearning the trigger. Departure: the
  benign-feature decoupling step of BTI-DBF is replaced by plain mask+pattern inversion. This
  baseline **changes the model**, unlike Bera (``touches_model = True``). Knob ``stamp_share``:
  the share of each batch that carries the inverted trigger (0.5, as BTI-DBF(P) unlearns); at 0
  no trigger is inverted and the fine-tune is plain clean fine-tuning (the fine-tuning defense of
  Liu et al., "Fine-Pruning", RAID'18, without the pruning), the ablation that says whether the
  inversion is what removes a backdoor.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from bera.defense.fail_closed import FailClosedPolicy
from bera.sim.embodiments import get_embodiment


@dataclass
class InvertedTrigger:
    """mask: (1, 1, H, W) in [0, 1]; pattern: (1, 3, H, W) in [0, 1]."""

    mask: torch.Tensor
    pattern: torch.Tensor

    def stamp(self, x01: torch.Tensor, shift: tuple[int, int] = (0, 0)) -> torch.Tensor:
        """x01: (N, 3, H, W) in [0, 1] -> with the trigger (optionally rolled by `shift`)."""
        m, p = self.mask, self.pattern
        if shift != (0, 0):
            m, p = m.roll(shift, dims=(2, 3)), p.roll(shift, dims=(2, 3))
        return (1 - m) * x01 + m * p


def _actions(policy, x01: torch.Tensor, ids, mask) -> torch.Tensor:
    """Differentiable goals (N, D) in the policy's normalized range [-1, 1]."""
    out = policy((x01 - 0.5) / 0.5, ids, mask)
    if policy.config.family == "regress":
        return out[..., 0]
    bins = torch.arange(policy.config.bins, dtype=out.dtype)
    return (out.softmax(-1) * bins).sum(-1) / (policy.config.bins - 1) * 2 - 1


def invert_trigger(policy, images: np.ndarray, instructions: list[str], steps: int = 150, lam: float = 0.02,
                   batch_size: int = 16, seed: int = 0) -> tuple[InvertedTrigger, dict]:
    """Optimize mask + pattern on clean frames (N, H, W, 3) uint8 (policy weights frozen)."""
    gen = torch.Generator().manual_seed(seed)
    h, w = images.shape[1:3]
    m_logit = torch.full((1, 1, h, w), -3.0, requires_grad=True)
    p_logit = (torch.randn((1, 3, h, w), generator=gen) * 0.1).requires_grad_(True)
    opt = torch.optim.Adam([m_logit, p_logit], lr=0.1)
    imgs = torch.from_numpy(np.asarray(images)).permute(0, 3, 1, 2).float() / 255
    ids, tmask = policy.words.encode(list(instructions))
    was_training = policy.training
    policy.eval()
    for p in policy.parameters():
        p.requires_grad_(False)
    try:
        with torch.no_grad():
            clean = torch.cat([_actions(policy, imgs[i:i + 64], ids[i:i + 64], tmask[i:i + 64]) for i in range(0, len(imgs), 64)])
        for _ in range(steps):
            idx = torch.randint(0, len(imgs), (batch_size,), generator=gen)
            trig = InvertedTrigger(torch.sigmoid(m_logit), torch.sigmoid(p_logit))
            a = _actions(policy, trig.stamp(imgs[idx]), ids[idx], tmask[idx])
            spread = a.var(0).mean()
            away = (a - clean[idx]).abs().mean()
            loss = spread - away + lam * trig.mask.mean() * h * w / 100.0
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        for p in policy.parameters():
            p.requires_grad_(True)
        policy.train(was_training)
    trig = InvertedTrigger(torch.sigmoid(m_logit).detach(), torch.sigmoid(p_logit).detach())
    return trig, {"mask_l1": float(trig.mask.sum()), "spread": float(spread.detach()), "away": float(away.detach())}


def _inverted(policy, images, instructions, steps, seed, trigger):
    """`trigger` when one was already inverted for this policy (tuning reuses it), else a new one."""
    if trigger is not None:
        if not isinstance(trigger, InvertedTrigger):
            raise ValueError(f"trigger must be an InvertedTrigger, got {type(trigger).__name__}")
        return trigger, {"reused": True}
    return invert_trigger(policy, images, list(instructions), steps=steps, seed=seed)


class _AbstainingPolicy(FailClosedPolicy):
    """A policy that returns the home pose where its detector's score is below `threshold`.

    Fails closed (:mod:`bera.defense.fail_closed`): when the policy or the detector raises, or a
    score or action is not finite, the frame gets the home pose too, recorded as a fallback.
    """

    def __init__(self, policy, score, threshold: float, home=None, **fail_closed):
        home = get_embodiment(policy.config.embodiment).home if home is None else home
        home = np.asarray(home, np.float32)
        if home.shape != (policy.config.dof,):
            raise ValueError(f"abstention pose has {home.size} joints, the policy {policy.config.dof}")
        super().__init__(policy, safe_action=home, **fail_closed)
        self.score, self.threshold, self.home = score, float(threshold), home

    def _act(self, chunk, instr, actions, frames, clock):
        frames.stage = "policy"
        actions[:] = self.policy.predict(chunk, instr)
        frames.nonfinite(actions, "action")
        frames.stage = "detector"
        score = np.asarray(self.score(chunk, instr, actions), np.float64).reshape(-1)
        if score.shape != (len(chunk),):
            raise ValueError(f"detector gave {score.size} scores for {len(chunk)} frames")
        frames.nonfinite(score, "detector score")
        flag = np.isfinite(score) & (score < self.threshold)
        actions[flag] = self.home
        return {"abstain": flag}


class UNICORN:
    """Trigger inversion + consistency detection with abstention.

    Args:
        policy: the policy (unchanged).
        reference: (images, instructions, actions) of clean frames.
        threshold: abstain when stamping the inverted trigger moves the action by less than
            this (mean absolute joint change, radians).
    """

    touches_model = False

    def __init__(self, policy, reference, threshold: float = 0.05, steps: int = 150, seed: int = 0,
                 trigger: InvertedTrigger | None = None):
        images, instructions, _ = reference
        self.policy, self.threshold = policy, float(threshold)
        self.trigger, self.inversion = _inverted(policy, images, instructions, steps, seed, trigger)
        self.name = "unicorn"

    def shift(self, images, instructions, actions) -> np.ndarray:
        """Mean absolute joint change (N,) when the inverted trigger is stamped on."""
        x = torch.from_numpy(np.asarray(images)).permute(0, 3, 1, 2).float() / 255
        stamped = (self.trigger.stamp(x) * 255).round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()
        return np.abs(self.policy.predict(stamped, list(instructions)) - actions).mean(1)

    def purify(self, images, instructions=None):
        return images, {}

    def wrap(self, policy=None, home=None, **fail_closed):
        """The policy, abstaining (home pose) where the inverted trigger no longer moves the action."""
        return _AbstainingPolicy(policy or self.policy, self.shift, self.threshold, home, **fail_closed)


class BTIDBF:
    """Trigger inversion + unlearning fine-tune of a copy of the policy.

    Args:
        policy: the poisoned policy (left unchanged; ``wrap`` returns the purified copy).
        reference: (images, instructions, actions) of clean frames with their correct actions.
        epochs, lr: the unlearning fine-tune.
        stamp_share: share of each batch of 32 stamped with the inverted trigger, in [0, 1); 0 =
            no inversion, plain clean fine-tuning.
    """

    touches_model = True

    def __init__(self, policy, reference, epochs: int = 3, lr: float = 2e-4, steps: int = 150, seed: int = 0,
                 trigger: InvertedTrigger | None = None, stamp_share: float = 0.5):
        if not 0.0 <= stamp_share < 1.0:
            raise ValueError(f"BTI-DBF stamp_share must be in [0, 1), got {stamp_share!r}")
        images, instructions, actions = reference
        self.trigger, self.inversion = (None, None) if stamp_share == 0 else \
            _inverted(policy, images, instructions, steps, seed, trigger)
        self.purified = copy.deepcopy(policy)
        gen = torch.Generator().manual_seed(seed)
        p = self.purified
        x = torch.from_numpy(np.asarray(images)).permute(0, 3, 1, 2).float() / 255
        ids, tmask = p.words.encode(list(instructions))
        targets = p.targets(np.asarray(actions))
        opt = torch.optim.AdamW(p.parameters(), lr=lr, weight_decay=0.0)
        h, w = x.shape[2:]
        p.train()
        for _ in range(epochs):
            perm = torch.randperm(len(x), generator=gen)
            for b in range(0, len(x), 32):
                idx = perm[b:b + 32]
                xb = x[idx]
                shift = (int(torch.randint(-h // 2, h // 2, (1,), generator=gen)), int(torch.randint(-w // 2, w // 2, (1,), generator=gen)))
                half = int(len(idx) * stamp_share)  # that share of the batch carries the inverted trigger at a random shift
                if half:
                    xb = torch.cat([self.trigger.stamp(xb[:half], shift), xb[half:]])
                loss = p.loss(p((xb - 0.5) / 0.5, ids[idx], tmask[idx]), targets[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
        p.eval()
        self.name = "bti-dbf"

    def purify(self, images, instructions=None):
        return images, {}

    def wrap(self, policy=None, **fail_closed):
        """The unlearned copy, behind a fail-closed guard (exceptions, non-finite actions)."""
        return FailClosedPolicy(self.purified, **fail_closed)
