"""Vision-tower adapters: one tapped forward pass -> patch tokens and attention maps.

``make_tap(model)`` picks the adapter: the reference policy, any timm ``VisionTransformer``, or
(with the ``hf`` extra) Hugging Face ``ViTModel``, ``Dinov2Model`` and ``SiglipVisionModel``.
"""

from __future__ import annotations

from bera.defense.adapters.base import FINAL, TapResult, VisionTap
from bera.defense.adapters.timm_vit import TimmViTTap


def make_tap(model) -> VisionTap:
    """The adapter for `model` (a policy with a ``vision`` tower, or a tower itself)."""
    from timm.models.vision_transformer import VisionTransformer

    if isinstance(model, VisionTransformer):
        return TimmViTTap(model)
    vision = getattr(model, "vision", None)
    if isinstance(vision, VisionTransformer):
        return TimmViTTap(vision)
    if getattr(getattr(model, "config", None), "model_type", None) is not None:
        from bera.defense.adapters.hf import HFViTTap

        return HFViTTap(model)
    raise TypeError(f"no adapter for {type(model).__name__}: expected a timm VisionTransformer, a policy "
                    f"with one as .vision, or a Hugging Face ViT / DINOv2 / SigLIP vision model")


__all__ = ["FINAL", "TapResult", "VisionTap", "TimmViTTap", "make_tap"]
