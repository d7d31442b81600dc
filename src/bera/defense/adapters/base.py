"""What a vision-tower adapter hands to the defense.

Bera runs in the paper's semi-white-box setting: token embeddings and attention maps of the
vision encoder are readable at test time. An adapter taps one forward pass of a vision tower
and returns a :class:`TapResult`:

* ``output``: what the tower itself returned (so a policy can go on from it, no second pass);
* ``features[layer]``: patch tokens after block ``layer`` (prefix tokens removed), (B, M, d);
  patch ``j`` is grid cell ``(j // grid_w, j % grid_w)``;
* ``attention(layer)``: head-wise attention probabilities of block ``layer``, (B, H, T, T), where
  T counts the prefix tokens (CLS, registers) first. Adapters may compute these lazily.

Layers are numbered from 0 to ``num_layers - 1``; negative numbers count from the end, and
``FINAL`` means the tower's final output (after its last norm), prefix removed.
"""

from __future__ import annotations

from typing import Callable, Protocol

import torch

#: Feature-layer key for the tower's final (normed) output.
FINAL = "final"


class TapResult:
    """One tapped forward pass.

    Args:
        output: the tower's own return value.
        features: layer -> (B, M, d) patch tokens.
        num_prefix: prefix tokens (CLS, registers) before the patch tokens.
        grid: (grid_h, grid_w) patch grid.
        pooled: (B, d) global embedding of the image (CLS of the final output, or the mean
            patch token when the tower has no CLS), or a callable of no argument that makes it
            when first read (most frames never need it: one tensor op less a step).
        attn_fn: layer -> (B, H, T, T), computed on demand.
    """

    def __init__(self, output, features: dict, num_prefix: int, grid: tuple[int, int],
                 pooled: torch.Tensor | Callable[[], torch.Tensor], attn_fn: Callable[[int], torch.Tensor]):
        self.output, self.features, self.num_prefix, self.grid = output, features, num_prefix, grid
        self._pooled, self.attn_fn = pooled, attn_fn
        self._attn_cache: dict = {}

    @property
    def pooled(self) -> torch.Tensor:
        """(B, d) global embedding (made on first read when given as a callable)."""
        if not isinstance(self._pooled, torch.Tensor):
            self._pooled = self._pooled()
        return self._pooled

    def attention(self, layer: int) -> torch.Tensor:
        """(B, H, T, T) attention probabilities of block `layer` (rows sum to 1)."""
        if layer not in self._attn_cache:
            self._attn_cache[layer] = self.attn_fn(layer)
        return self._attn_cache[layer]


class VisionTap(Protocol):
    """An adapter: knows a tower's geometry and taps its forward pass."""

    num_layers: int
    num_prefix: int
    grid: tuple[int, int]
    patch_size: int
    image_size: tuple[int, int]

    def run(self, pixels: torch.Tensor, feature_layers, attn_layers) -> TapResult:
        """pixels: (B, 3, H, W) as the tower expects them -> TapResult."""
        ...

    def fingerprint(self) -> str:
        """sha256 of the tower's weights (calibration artifacts are tied to it)."""
        ...


class TapBase:
    """Shared by the adapters: the weights fingerprint of ``self.model``, computed once."""

    model: torch.nn.Module
    _fingerprint: str | None = None

    def fingerprint(self) -> str:
        if self._fingerprint is None:
            self._fingerprint = weights_fingerprint(self.model)
        return self._fingerprint


def normalize_layer(layer, num_layers: int):
    """Map a layer spec (int, negative int, or FINAL) to a canonical key."""
    if layer == FINAL:
        return FINAL
    if not isinstance(layer, int):
        raise ValueError(f"layer must be an int or {FINAL!r}, got {layer!r}")
    idx = layer + num_layers if layer < 0 else layer
    if not 0 <= idx < num_layers:
        raise ValueError(f"layer {layer} out of range for a tower with {num_layers} blocks")
    return idx


def weights_fingerprint(module: torch.nn.Module) -> str:
    """sha256 over the module's parameters and buffers (names, shapes and values)."""
    import hashlib

    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().cpu().contiguous().view(-1).to(torch.float64).numpy().tobytes())
    return h.hexdigest()
