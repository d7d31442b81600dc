"""Tokenizers for the reference policy: words of the instruction, bins of the action.

* :class:`WordTokenizer`: lower-cased word pieces over a fixed vocabulary (saved with the
  checkpoint); unknown words map to ``[UNK]``, so any instruction can be encoded.
* :class:`ActionTokenizer`: OpenVLA-style discretization, ``bins`` uniform bins per joint over
  a per-joint range fitted on the training labels (Kim et al., "OpenVLA", 2024).
"""

from __future__ import annotations

import re

import numpy as np
import torch

PAD, UNK = "[PAD]", "[UNK]"
#: instructions whose token ids a tokenizer keeps (pure function of the text; cleared when full)
KNOWN = 1024
_WORD = re.compile(r"[a-z0-9]+")


def words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


class WordTokenizer:
    """Instruction -> token ids.

    Args:
        vocab: the words; ``[PAD]`` and ``[UNK]`` are added in front.
        max_len: token slots per instruction (longer instructions are refused, not cut).
    """

    def __init__(self, vocab: list[str] | tuple[str, ...], max_len: int = 16):
        if max_len < 1:
            raise ValueError(f"max_len must be >= 1, got {max_len}")
        base = [w for w in vocab if w not in (PAD, UNK)]
        self.vocab = [PAD, UNK, *dict.fromkeys(base)]
        self.index = {w: i for i, w in enumerate(self.vocab)}
        self.max_len = max_len
        self._known: dict[str, tuple[int, ...]] = {}  # instruction -> its ids (a valid one), at most KNOWN

    @classmethod
    def from_texts(cls, texts, max_len: int = 16) -> "WordTokenizer":
        vocab = sorted({w for t in texts for w in words(t)})
        return cls(vocab, max_len)

    def __len__(self) -> int:
        return len(self.vocab)

    def token_lists(self, texts: list[str]) -> list[tuple[int, ...]]:
        """The token ids of each instruction, checked (a list of non-empty strings of at most
        ``max_len`` words), without building tensors."""
        if isinstance(texts, str):
            raise TypeError("encode takes a list of instructions, not one string")
        if not hasattr(texts, "__len__"):
            raise TypeError(f"encode takes a list of instructions, got {type(texts).__name__}")
        out = []
        for i, t in enumerate(texts):
            if not isinstance(t, str):
                raise TypeError(f"instruction {i} must be a string, got {type(t).__name__}")
            toks = self._known.get(t)
            if toks is not None:  # a closed loop sends one instruction every step: tokenized once
                out.append(toks)
                continue
            toks = [self.index.get(w, 1) for w in words(t)]
            if not toks:
                raise ValueError(f"instruction {t!r} has no words")
            if len(toks) > self.max_len:
                raise ValueError(f"instruction {t!r} has {len(toks)} words; the policy takes at most {self.max_len}")
            if len(self._known) >= KNOWN:
                self._known.clear()
            self._known[t] = toks = tuple(toks)
            out.append(toks)
        return out

    def encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Token ids (B, L) int64 and mask (B, L) bool, 1 = real token."""
        rows = [(*toks, *(0,) * (self.max_len - len(toks))) for toks in self.token_lists(texts)]
        ids = torch.tensor(rows, dtype=torch.long).reshape(len(rows), self.max_len)
        return ids, ids != 0


class ActionTokenizer:
    """Continuous joint goals <-> bin indices.

    Args:
        low: (D,) lower end of each joint's range.
        high: (D,) upper end.
        bins: bins per joint (OpenVLA: 256).
    """

    def __init__(self, low, high, bins: int = 256):
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        if self.low.shape != self.high.shape or self.low.ndim != 1:
            raise ValueError(f"low and high must be matching 1-D arrays, got {self.low.shape} and {self.high.shape}")
        if not np.all(self.high > self.low):
            raise ValueError(f"every joint range needs high > low, got low={self.low} high={self.high}")
        if bins < 2:
            raise ValueError(f"bins must be >= 2, got {bins}")
        self.bins = int(bins)
        self.width = (self.high - self.low) / self.bins

    @classmethod
    def fit(cls, actions: np.ndarray, bins: int = 256, margin: float = 0.02) -> "ActionTokenizer":
        """Range = the labels' min..max per joint, widened by `margin` of the span on each side."""
        a = np.asarray(actions, dtype=np.float64)
        lo, hi = a.min(0), a.max(0)
        span = np.maximum(hi - lo, 1e-3)
        return cls(lo - margin * span, hi + margin * span, bins)

    @property
    def centers(self) -> np.ndarray:
        """(D, bins) bin centre values."""
        return self.low[:, None] + (np.arange(self.bins)[None, :] + 0.5) * self.width[:, None]

    def encode(self, actions: np.ndarray) -> np.ndarray:
        """(N, D) goals -> (N, D) int64 bins. Values outside the range raise: nothing is clipped."""
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != len(self.low):
            raise ValueError(f"actions must be (N, {len(self.low)}), got {a.shape}")
        out = (a < self.low) | (a > self.high)
        if out.any():
            n, j = np.argwhere(out)[0]
            raise ValueError(f"action {a[n, j]:.4f} of joint {j} (row {n}) lies outside the tokenizer range "
                             f"[{self.low[j]:.4f}, {self.high[j]:.4f}]")
        idx = np.floor((a - self.low) / self.width).astype(np.int64)
        return np.minimum(idx, self.bins - 1)  # a == high lands in the last bin

    def decode(self, bins: np.ndarray) -> np.ndarray:
        """(N, D) bins -> (N, D) bin centres."""
        b = np.asarray(bins)
        if b.min() < 0 or b.max() >= self.bins:
            raise ValueError(f"bin ids must be in [0, {self.bins}), got range [{b.min()}, {b.max()}]")
        return self.low + (b + 0.5) * self.width

    def decode_probs(self, probs: torch.Tensor, window: int = 4) -> np.ndarray:
        """(N, D, bins) probabilities -> (N, D) goals: expectation over the bins within
        `window` of the most likely one (sharper than the bare argmax's bin centre)."""
        p = probs.detach().double().cpu()
        top = p.argmax(-1, keepdim=True)
        ar = torch.arange(self.bins).view(1, 1, -1)
        near = (ar - top).abs() <= window
        w = p * near
        w = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
        centers = torch.as_tensor(self.centers)[None]
        return (w * centers).sum(-1).numpy()
