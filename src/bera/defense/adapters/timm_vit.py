"""Adapter for any timm ``VisionTransformer`` (and so the reference policy's vision tower).

The tap runs the model's own ``forward_features`` with hooks, so its output is exactly what the
model returns. Attention is recomputed from the queries and keys of the tapped blocks (the
block inputs are kept; the q/k projection runs only when AFM asks), which works whether the
model uses fused scaled-dot-product attention or the eager path, and costs nothing on frames
whose attention is never read. CLS and register prefix tokens are handled.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from timm.models.vision_transformer import VisionTransformer

from bera.defense.adapters.base import FINAL, TapBase, TapResult, normalize_layer


def attention_from_input(attn, x: torch.Tensor) -> torch.Tensor:
    """Attention probabilities of a timm ``Attention`` module for its input x: (B, N, C) -> (B, H, N, N)."""
    b, n, _ = x.shape
    dim = attn.num_heads * attn.head_dim
    w = attn.qkv.weight[: 2 * dim]
    bias = attn.qkv.bias[: 2 * dim] if attn.qkv.bias is not None else None
    qk = F.linear(x, w, bias).reshape(b, n, 2, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4)
    q, k = attn.q_norm(qk[0]), attn.k_norm(qk[1])
    return ((q * attn.scale) @ k.transpose(-2, -1)).softmax(dim=-1)


class TimmViTTap(TapBase):
    """Tap a timm ``VisionTransformer``.

    Args:
        model: the tower (unchanged; hooks live only during :meth:`run`).
    """

    def __init__(self, model: VisionTransformer):
        if not isinstance(model, VisionTransformer):
            raise TypeError(f"TimmViTTap needs a timm VisionTransformer, got {type(model).__name__}")
        self.model = model
        self.num_layers = len(model.blocks)
        self.num_prefix = int(model.num_prefix_tokens)
        self.grid = tuple(int(g) for g in model.patch_embed.grid_size)
        ps = model.patch_embed.patch_size
        self.patch_size = int(ps[0] if isinstance(ps, (tuple, list)) else ps)
        self.image_size = tuple(int(s) for s in model.patch_embed.img_size)

    def run(self, pixels: torch.Tensor, feature_layers=(FINAL,), attn_layers=()) -> TapResult:
        """pixels: (B, 3, H, W) -> TapResult (see :mod:`bera.defense.adapters.base`)."""
        feats = {normalize_layer(l, self.num_layers) for l in feature_layers}
        attns = sorted({normalize_layer(l, self.num_layers) for l in attn_layers} - {FINAL})
        store, inputs, handles = {}, {}, []
        try:
            for i in feats - {FINAL}:
                handles.append(self.model.blocks[i].register_forward_hook(
                    lambda m, a, out, i=i: store.__setitem__(i, out)))
            for i in attns:
                handles.append(self.model.blocks[i].attn.register_forward_pre_hook(
                    lambda m, a, i=i: inputs.__setitem__(i, a[0])))
            out = self.model.forward_features(pixels)
        finally:
            for h in handles:
                h.remove()
        p = self.num_prefix
        features = {i: t[:, p:] for i, t in store.items()}
        if FINAL in feats:
            features[FINAL] = out[:, p:]
        pooled = out[:, 0] if self.model.cls_token is not None else out[:, p:].mean(1)

        def attn_fn(layer: int) -> torch.Tensor:
            layer = normalize_layer(layer, self.num_layers)
            if layer not in inputs:
                raise KeyError(f"attention of block {layer} was not tapped; tapped: {sorted(inputs)}")
            with torch.no_grad():
                return attention_from_input(self.model.blocks[layer].attn, inputs[layer])

        return TapResult(output=out, features=features, num_prefix=p, grid=self.grid, pooled=pooled, attn_fn=attn_fn)
