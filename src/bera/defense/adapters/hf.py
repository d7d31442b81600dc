"""Adapters for Hugging Face vision towers: ``ViTModel``, ``Dinov2Model`` (and the registers
variant) and ``SiglipVisionModel``, behind the ``hf`` extra (``pip install bera[hf]``).

Attention maps come from the model's eager attention path (``output_attentions=True``); a model
built with SDPA or flash attention is switched to eager, since those kernels never form the
attention matrix. SigLIP has no CLS token: every token is a patch token.
"""

from __future__ import annotations

import torch

from bera.defense.adapters.base import FINAL, TapBase, TapResult, normalize_layer

SUPPORTED = ("vit", "dinov2", "dinov2_with_registers", "siglip_vision_model")


class HFViTTap(TapBase):
    """Tap a Hugging Face ViT-family vision model.

    Args:
        model: a ``ViTModel``, ``Dinov2Model``, ``Dinov2WithRegistersModel`` or
            ``SiglipVisionModel`` (built any way; no weights are downloaded here).
    """

    def __init__(self, model):
        cfg = getattr(model, "config", None)
        kind = getattr(cfg, "model_type", None)
        if kind not in SUPPORTED:
            raise TypeError(f"unsupported Hugging Face model type {kind!r}; supported: {SUPPORTED}")
        if getattr(cfg, "_attn_implementation", "eager") != "eager":
            if not hasattr(model, "set_attn_implementation"):
                raise ValueError("the model does not use eager attention and cannot be switched; build it with attn_implementation='eager'")
            model.set_attn_implementation("eager")
        self.model = model
        self.kind = kind
        self.num_layers = int(cfg.num_hidden_layers)
        regs = int(getattr(cfg, "num_register_tokens", 0) or 0)
        self.num_prefix = 0 if kind == "siglip_vision_model" else 1 + regs
        size = cfg.image_size if isinstance(cfg.image_size, (tuple, list)) else (cfg.image_size, cfg.image_size)
        self.image_size = tuple(int(s) for s in size)
        self.patch_size = int(cfg.patch_size)
        self.grid = (self.image_size[0] // self.patch_size, self.image_size[1] // self.patch_size)

    def run(self, pixels: torch.Tensor, feature_layers=(FINAL,), attn_layers=()) -> TapResult:
        """pixels: (B, 3, H, W) model-normalized -> TapResult."""
        feats = {normalize_layer(l, self.num_layers) for l in feature_layers}
        attns = {normalize_layer(l, self.num_layers) for l in attn_layers} - {FINAL}
        out = self.model(pixel_values=pixels, output_attentions=bool(attns), output_hidden_states=True)
        p = self.num_prefix
        hidden = out.hidden_states  # (embeddings, block 0 output, ..., block L-1 output)
        features = {i: hidden[i + 1][:, p:] for i in feats - {FINAL}}
        if FINAL in feats:
            features[FINAL] = out.last_hidden_state[:, p:]
        last = out.last_hidden_state
        pooled = last[:, 0] if p > 0 else last.mean(1)
        attentions = out.attentions

        def attn_fn(layer: int) -> torch.Tensor:
            layer = normalize_layer(layer, self.num_layers)
            if layer not in attns:
                raise KeyError(f"attention of block {layer} was not tapped; tapped: {sorted(attns)}")
            return attentions[layer]

        return TapResult(output=out, features=features, num_prefix=p, grid=self.grid, pooled=pooled, attn_fn=attn_fn)
