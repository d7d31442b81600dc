"""Adapter for any timm ``VisionTransformer`` (and so the reference policy's vision tower).

The tap runs a plain timm ViT's ``forward_features`` step by step, keeping the blocks' outputs it
needs (any other model: its own ``forward_features`` with hooks), so its output is exactly what the
model returns (the tests check both). Attention is recomputed from the queries and keys of the tapped blocks (the
block inputs are kept; norm and q/k projection run only when AFM asks), which works whether the
model uses fused scaled-dot-product attention or the eager path, and costs nothing on frames
whose attention is never read. CLS and register prefix tokens are handled.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from timm.models.vision_transformer import Block, VisionTransformer

from bera.defense.adapters.base import FINAL, TapBase, TapResult, normalize_layer


def attention_from_input(attn, x: torch.Tensor) -> torch.Tensor:
    """Attention probabilities of a timm ``Attention`` module for its input x: (B, N, C) -> (B, H, N, N)."""
    b, n, _ = x.shape
    dim = attn.num_heads * attn.head_dim
    w = attn.qkv.weight[: 2 * dim]
    bias = attn.qkv.bias[: 2 * dim] if attn.qkv.bias is not None else None
    qk = F.linear(x, w, bias).reshape(b, n, 2, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4)
    q, k = qk[0], qk[1]
    if not isinstance(attn.q_norm, torch.nn.Identity):  # (a module call costs microseconds: skip Identity)
        q = attn.q_norm(q)
    if not isinstance(attn.k_norm, torch.nn.Identity):
        k = attn.k_norm(k)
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
        self._plans: dict = {}  # (feature layers, attention layers, block types) -> run's plan

    def _plan(self, feature_layers: tuple, attn_layers: tuple) -> tuple:
        """(feature layers, attention layers, those of timm Blocks, blocks to hook, hooked
        feature layers) for one request, worked out once (``run`` is called on every frame
        with the same layers)."""
        key = (feature_layers, attn_layers)  # the block types are read when a request is first planned
        if key not in self._plans:
            feats = frozenset(normalize_layer(l, self.num_layers) for l in feature_layers)
            attns = tuple(sorted({normalize_layer(l, self.num_layers) for l in attn_layers} - {FINAL}))
            std = frozenset(i for i in attns if type(self.model.blocks[i]) is Block)  # input: blocks[i].norm1(block input)
            hooked = tuple(sorted((feats - {FINAL}) | {i - 1 for i in std if i > 0} | ({0} & std)))
            self._plans = {**self._plans, key: (feats, attns, std, hooked, tuple(sorted(feats - {FINAL})))}
        return self._plans[key]

    def run(self, pixels: torch.Tensor, feature_layers=(FINAL,), attn_layers=()) -> TapResult:
        """pixels: (B, 3, H, W) -> TapResult (see :mod:`bera.defense.adapters.base`).

        A timm ``Block``'s attention input is its ``norm1`` of the block's input, the previous
        block's output, so keeping a block's output serves its features and the next block's
        attention (``norm1`` runs again only when the attention is asked for). A plain timm
        ``VisionTransformer`` is run block by block, keeping what is asked (:meth:`_forward_keeping`);
        any other (a subclass, hooked or checkpointed blocks, other block types) runs its own
        ``forward_features`` with hooks that live only during the pass."""
        feats, attns, std, hooked, block_feats = self._plan(tuple(feature_layers), tuple(attn_layers))
        blocks = self.model.blocks
        outs, ins = {}, {}
        if not (set(attns) - std) and self._plain():
            out = self._forward_keeping(pixels, hooked, outs, ins)
        else:
            out = self._forward_hooked(pixels, attns, std, hooked, outs, ins)
        p = self.num_prefix
        features = {i: outs[i][:, p:] for i in block_feats}
        if FINAL in feats:
            features[FINAL] = out[:, p:]
        cls = self.model.cls_token is not None
        pooled = (lambda: out[:, 0]) if cls else (lambda: out[:, p:].mean(1))  # made when first read

        def attn_fn(layer: int) -> torch.Tensor:
            layer = normalize_layer(layer, self.num_layers)
            if layer not in attns:
                raise KeyError(f"attention of block {layer} was not tapped; tapped: {attns}")
            with torch.no_grad():
                if layer in std:
                    x = ins[0] if layer == 0 else outs[layer - 1]
                    return attention_from_input(blocks[layer].attn, blocks[layer].norm1(x))
                return attention_from_input(blocks[layer].attn, ins[("attn", layer)])

        return TapResult(output=out, features=features, num_prefix=p, grid=self.grid, pooled=pooled, attn_fn=attn_fn)

    def _plain(self) -> bool:
        """The model's ``forward_features`` is timm's own, its blocks an ``nn.Sequential`` with
        no hooks and no gradient checkpointing: :meth:`_forward_keeping` is that very pass."""
        m = self.model
        b = m.blocks
        return (type(m).forward_features is VisionTransformer.forward_features and type(b) is torch.nn.Sequential
                and not m.grad_checkpointing and not (b._forward_hooks or b._forward_pre_hooks))

    def _forward_keeping(self, pixels: torch.Tensor, keep: tuple, outs: dict, ins: dict) -> torch.Tensor:
        """pixels: (B, 3, H, W) -> (B, T, d), timm's ``forward_features`` step by step (no hook:
        registering one costs tens of microseconds a pass), keeping the outputs of the blocks in
        `keep` in `outs` and block 0's input in ``ins[0]``. The tests check it equals
        ``forward_features`` exactly."""
        m = self.model
        x = m.norm_pre(m.patch_drop(m._pos_embed(m.patch_embed(pixels))))
        ins[0] = x
        for i, blk in enumerate(m.blocks):
            x = blk(x)
            if i in keep:
                outs[i] = x
        return m.norm(x)

    def _forward_hooked(self, pixels, attns, std, hooked, outs: dict, ins: dict) -> torch.Tensor:
        """pixels: (B, 3, H, W) -> (B, T, d) by the model's own ``forward_features``, with hooks
        filling `outs` (block outputs) and `ins` (block 0's input, other block types' attention
        inputs) that live only during the pass."""
        blocks, handles = self.model.blocks, []

        def keep(i):
            def hook(m, args, out):
                outs[i] = out
                if i == 0:
                    ins[0] = args[0]
            return hook

        try:
            for i in hooked:
                handles.append(blocks[i].register_forward_hook(keep(i)))
            for i in set(attns) - std:
                handles.append(blocks[i].attn.register_forward_pre_hook(lambda m, a, i=i: ins.__setitem__(("attn", i), a[0])))
            return self.model.forward_features(pixels)
        finally:
            for h in handles:
                h.remove()
