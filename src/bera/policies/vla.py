"""The reference VLA-style policy: a timm ViT vision tower, instruction tokens, a fusion
transformer, and an OpenVLA-style 256-bin action head trained with cross-entropy.

It stands in for the paper's fine-tuned VLAs (OpenVLA: Kim et al. 2024): the vision encoder is a
stock timm ``VisionTransformer`` (built with random init, no download), so what the defense does
to it carries over to timm-based VLA stacks. The language side is a word embedding table feeding,
with the image tokens and one query token per joint, a small transformer (the "language
backbone" analogue); each joint's query token is read out as logits over ``bins`` bins.

Interface (LeRobot-style): ``select_action(observation) -> action``, batched
``predict(images, instructions)``, ``reset()``. Tensor entry points are split so that a defense
can reuse the policy's own vision pass: ``encode_images`` then ``action_logits``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from timm.models.vision_transformer import VisionTransformer

from bera.defense.base import check_instructions, check_observation
from bera.policies.tokenizers import ActionTokenizer, WordTokenizer


@dataclass(frozen=True)
class PolicyConfig:
    """Shape of the reference policy.

    Args:
        embodiment: arm the action space belongs to.
        joint_names: controlled joints, in action order.
        tasks: task names seen in training.
        image_size: square input side (pixels).
        patch_size: ViT patch size; ``(image_size / patch_size)^2`` patch tokens plus CLS.
        embed_dim, depth, num_heads, mlp_ratio: ViT size.
        fusion_depth: layers of the fusion transformer.
        vocab: instruction vocabulary (words).
        max_words: instruction token slots.
        bins: action bins per joint.
        action_low, action_high: per-joint bin range (fitted on the training labels).
        label_sigma: width (in bins) of the Gaussian soft target of the cross-entropy; 0 gives
            the plain one-hot cross-entropy of the paper's equation 1.
        decode_window: bins either side of the most likely one averaged when decoding.
        sincos_init: start the ViT's learned position embedding from 2-D sin-cos codes.
        readout: "query" (each joint's query token -> logits) or "spatial" (the patch tokens,
            each with its own weights, plus the pooled queries -> an MLP -> logits).
        family: "reference" (OpenVLA-style: 256-bin action tokens, cross-entropy) or
            "regress" (DexGraspVLA-style: register tokens in the ViT, continuous joint goals
            regressed with a smooth L1 loss on the range-normalized action).
        reg_tokens: ViT register tokens (the "regress" family uses 4).
    """

    embodiment: str = "xarm6"
    joint_names: tuple[str, ...] = ()
    tasks: tuple[str, ...] = ()
    image_size: int = 128
    patch_size: int = 16
    embed_dim: int = 128
    depth: int = 6
    num_heads: int = 4
    mlp_ratio: float = 4.0
    fusion_depth: int = 2
    vocab: tuple[str, ...] = ()
    max_words: int = 16
    bins: int = 256
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    label_sigma: float = 1.0
    decode_window: int = 4
    sincos_init: bool = True
    readout: str = "spatial"
    family: str = "reference"
    reg_tokens: int = 0
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError(f"patch size {self.patch_size} must divide the image size {self.image_size}")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} must be divisible by num_heads {self.num_heads}")
        for name in ("depth", "num_heads", "fusion_depth", "max_words", "bins"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        d = len(self.joint_names)
        if d == 0:
            raise ValueError("joint_names must name at least one joint")
        if len(self.action_low) != d or len(self.action_high) != d:
            raise ValueError(f"action_low/high need {d} values (one per joint), got {len(self.action_low)}/{len(self.action_high)}")
        if not self.vocab:
            raise ValueError("vocab must not be empty")
        if self.family not in FAMILIES:
            raise ValueError(f"policy family must be one of {FAMILIES}, got {self.family!r}")
        if self.family == "regress" and self.readout != "spatial":
            raise ValueError("the regress family uses the spatial read-out")
        if self.reg_tokens < 0:
            raise ValueError(f"reg_tokens must be >= 0, got {self.reg_tokens}")
        if self.readout not in ("query", "spatial"):
            raise ValueError(f"readout must be 'query' or 'spatial', got {self.readout!r}")
        if self.label_sigma < 0:
            raise ValueError(f"label_sigma must be >= 0, got {self.label_sigma}")

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def grid(self) -> int:
        """Patches per image side."""
        return self.image_size // self.patch_size

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown policy config fields {sorted(unknown)}")
        d = dict(d)
        for k in ("joint_names", "tasks", "vocab", "action_low", "action_high"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


IMAGE_MEAN, IMAGE_STD = 0.5, 0.5
SPATIAL_DIM, SPATIAL_HIDDEN = 16, 512
FAMILIES = ("reference", "regress")


def sincos_2d(dim: int, grid: int) -> torch.Tensor:
    """Fixed 2-D sine-cosine position codes: (grid * grid, dim), row-major patch order."""
    if dim % 4:
        raise ValueError(f"sin-cos position codes need dim divisible by 4, got {dim}")
    q = dim // 4
    omega = 1.0 / (10000 ** (torch.arange(q, dtype=torch.float64) / q))
    ys, xs = torch.meshgrid(torch.arange(grid, dtype=torch.float64), torch.arange(grid, dtype=torch.float64), indexing="ij")
    out = []
    for pos in (ys.flatten(), xs.flatten()):
        ang = pos[:, None] * omega[None]
        out += [ang.sin(), ang.cos()]
    return torch.cat(out, dim=1).float()


class VLAPolicy(nn.Module):
    """Instruction-conditioned policy image -> goal joint configuration.

    Args:
        config: a :class:`PolicyConfig`.
        init: initialize the weights (False: leave them as allocated, for a model whose every
            weight is loaded next, or a shape-only model on the meta device).
    """

    def __init__(self, config: PolicyConfig, init: bool = True):
        super().__init__()
        self.config = config
        c = config
        self.vision = VisionTransformer(
            img_size=c.image_size, patch_size=c.patch_size, num_classes=0, global_pool="",
            embed_dim=c.embed_dim, depth=c.depth, num_heads=c.num_heads, mlp_ratio=c.mlp_ratio,
            class_token=True, reg_tokens=c.reg_tokens, weight_init="" if init else "skip",
        )
        self.words = WordTokenizer(list(c.vocab), c.max_words)
        self.actions = ActionTokenizer(c.action_low, c.action_high, c.bins)
        d = c.embed_dim
        self.text_embed = nn.Embedding(len(self.words), d, padding_idx=0)
        self.text_pos = nn.Parameter(torch.zeros(1, c.max_words, d))
        self.type_embed = nn.Parameter(torch.zeros(3, d))  # image, text, action-query tokens
        self.action_queries = nn.Parameter(torch.randn(c.dof, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, c.num_heads, int(d * c.mlp_ratio), dropout=0.0,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.fusion = nn.TransformerEncoder(layer, c.fusion_depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        if c.readout == "query":
            self.head = nn.Linear(d, c.bins)
        else:
            r = SPATIAL_DIM
            self.spatial_proj = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, r))
            self.spatial_head = nn.Sequential(
                nn.Linear(c.grid ** 2 * r + d, SPATIAL_HIDDEN), nn.GELU(), nn.Linear(SPATIAL_HIDDEN, c.dof * self.out_per_joint)
            )
        if not init:
            return
        nn.init.trunc_normal_(self.text_pos, std=0.02)
        nn.init.trunc_normal_(self.type_embed, std=0.02)
        if c.sincos_init:
            with torch.no_grad():  # 2-D sin-cos start for the learned position embedding (as in MAE)
                pe = sincos_2d(c.embed_dim, c.grid)
                self.vision.pos_embed[0, self.vision.num_prefix_tokens:] = pe
                self.vision.pos_embed[0, : self.vision.num_prefix_tokens] = 0.0

    # ------------------------------------------------------------ tensors
    @property
    def out_per_joint(self) -> int:
        """Outputs per joint: bin logits (reference) or one normalized value (regress)."""
        return 1 if self.config.family == "regress" else self.config.bins

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @property
    def num_prefix_tokens(self) -> int:
        return self.vision.num_prefix_tokens

    def preprocess(self, images) -> torch.Tensor:
        """images: (N, H, W, 3) uint8 -> pixels: (N, 3, H, W) float, normalized."""
        if isinstance(images, np.ndarray):
            if images.dtype != np.uint8:
                raise ValueError(f"images must be uint8 in [0, 255], got {images.dtype}")
            images = torch.from_numpy(np.ascontiguousarray(images))
        if not isinstance(images, torch.Tensor):
            raise TypeError(f"images must be a numpy array or tensor, got {type(images).__name__}")
        s = self.config.image_size
        if images.ndim != 4 or images.shape[1:] != (s, s, 3):
            raise ValueError(f"images must be (N, {s}, {s}, 3), got {tuple(images.shape)}")
        if images.dtype != torch.uint8:
            raise ValueError(f"images must be uint8 in [0, 255], got {images.dtype}")
        if images.shape[0] == 0:
            raise ValueError("empty batch")
        x = images.to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        return (x - IMAGE_MEAN) / IMAGE_STD

    def encode_images(self, pixels: torch.Tensor) -> torch.Tensor:
        """pixels: (N, 3, H, W) -> vision tokens: (N, 1 + M, d), CLS first (final norm applied)."""
        return self.vision.forward_features(pixels)

    def _fusion_input(self, vis_tokens: torch.Tensor, text_ids: torch.Tensor, text_mask: torch.Tensor):
        """vis_tokens: (N, T, d), text_ids/text_mask: (N, L) -> the fusion's input x: (N, T + L + D, d)
        (image, text, action-query tokens) and its key padding mask: (N, T + L + D), True = ignore
        (padded text slots)."""
        n = vis_tokens.shape[0]
        img = vis_tokens + self.type_embed[0]
        txt = self.text_embed(text_ids) + self.text_pos[:, : text_ids.shape[1]] + self.type_embed[1]
        qry = (self.action_queries + self.type_embed[2]).unsqueeze(0).expand(n, -1, -1)
        x = torch.cat([img, txt, qry], dim=1)
        pad = torch.cat([
            torch.zeros(n, img.shape[1], dtype=torch.bool, device=x.device), ~text_mask.to(x.device),
            torch.zeros(n, qry.shape[1], dtype=torch.bool, device=x.device),
        ], dim=1)
        return x, pad

    def action_logits(self, vis_tokens: torch.Tensor, text_ids: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
        """vis_tokens: (N, T, d), text_ids/text_mask: (N, L) -> logits: (N, D, bins)."""
        return self.logits_from_fused(self.fuse(vis_tokens, text_ids, text_mask))

    def fuse(self, vis_tokens: torch.Tensor, text_ids: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
        """vis_tokens: (N, T, d), text_ids/text_mask: (N, L) -> the fusion's output x: (N, T + L + D, d)."""
        x, pad = self._fusion_input(vis_tokens, text_ids, text_mask)
        return self.fusion(x, src_key_padding_mask=pad)

    def fusion_states(self, x: torch.Tensor) -> dict:
        """x: (N, S, d) the fusion's output -> {"cls": (N, 1, d) its CLS position, "patches": (N, M, d)
        its patch positions}: the instruction-conditioned states the read-out acts on (Bera's frame
        gate reads their means, :mod:`bera.defense.frame`)."""
        p = self.num_prefix_tokens
        return {"cls": x[:, :1], "patches": x[:, p:p + self.config.grid ** 2]}

    def logits_from_fused(self, x: torch.Tensor) -> torch.Tensor:
        """x: (N, S, d) the fusion's output -> logits: (N, D, bins)."""
        n = x.shape[0]
        if self.config.readout == "query":
            return self.head(self.norm(x[:, -self.config.dof:]))
        # "spatial": every patch token keeps its own weights in the read-out, so where an
        # object lies maps straight to the action, with the instruction mixed in by the fusion.
        p = self.num_prefix_tokens
        patches = self.spatial_proj(x[:, p:p + self.config.grid ** 2]).flatten(1)
        query = self.norm(x[:, -self.config.dof:]).mean(1)
        return self.spatial_head(torch.cat([patches, query], dim=1)).view(n, self.config.dof, self.out_per_joint)

    def fusion_attention(self, vis_tokens: torch.Tensor, text_ids: torch.Tensor, text_mask: torch.Tensor,
                         layers: int | None = None) -> torch.Tensor:
        """Attention of every fusion layer (head mean), in the first `layers` layers (default all).

        vis_tokens: (N, T, d), text_ids/text_mask: (N, L) -> attn: (layers, N, S, S), S = T + L + D
        (image, text, action-query tokens, in that order)."""
        x, pad = self._fusion_input(vis_tokens, text_ids, text_mask)
        out = []
        for layer in list(self.fusion.layers)[:layers]:
            h = layer.norm1(x)
            _, w = layer.self_attn(h, h, h, key_padding_mask=pad, need_weights=True, average_attn_weights=True)
            out.append(w)
            if len(out) < (layers or len(self.fusion.layers)):
                x = layer(x, src_key_padding_mask=pad)
        return torch.stack(out)

    def text_relevance(self, vis_tokens: torch.Tensor, text_ids: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
        """How much the instruction attends to each patch in the first fusion layer (head mean).

        vis_tokens: (N, T, d), text_ids/text_mask: (N, L) -> relevance: (N, M) over patch tokens.
        """
        w = self.fusion_attention(vis_tokens, text_ids, text_mask, layers=1)[0]
        t0, p = vis_tokens.shape[1], self.num_prefix_tokens
        rows = w[:, t0:t0 + text_ids.shape[1], p:t0]  # text queries -> patch keys
        m = text_mask.to(w.dtype).unsqueeze(-1)
        return (rows * m).sum(1) / m.sum(1).clamp_min(1.0)

    def forward(self, pixels: torch.Tensor, text_ids: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
        """pixels: (N, 3, H, W) -> logits: (N, D, bins)."""
        return self.action_logits(self.encode_images(pixels), text_ids.to(pixels.device), text_mask.to(pixels.device))

    def targets(self, actions: np.ndarray) -> torch.Tensor:
        """Training targets for goals (N, D): bin ids (reference) or range-normalized values
        in [-1, 1] (regress). Goals outside the action range raise; nothing is clipped."""
        bins = self.actions.encode(actions)  # validates the range for both families
        if self.config.family == "reference":
            return torch.from_numpy(bins)
        a = (np.asarray(actions, np.float64) - self.actions.low) / (self.actions.high - self.actions.low)
        return torch.from_numpy(a * 2 - 1).float()

    def loss(self, logits: torch.Tensor, targets: torch.Tensor, sigma: float | None = None) -> torch.Tensor:
        """Reference: cross-entropy over action bins, logits (N, D, bins), targets (N, D) int64;
        the target is a Gaussian over bins of width `sigma` (default ``config.label_sigma``),
        0 gives the one-hot cross-entropy. Regress: smooth L1, outputs (N, D, 1), targets (N, D)."""
        if self.config.family == "regress":
            return F.smooth_l1_loss(logits[..., 0], targets.float(), beta=0.02)
        sigma = self.config.label_sigma if sigma is None else sigma
        if sigma <= 0:
            return F.cross_entropy(logits.flatten(0, 1), targets.flatten())
        ar = torch.arange(self.config.bins, device=logits.device).view(1, 1, -1)
        soft = torch.exp(-0.5 * ((ar - targets.unsqueeze(-1)) / sigma) ** 2)
        soft = soft / soft.sum(-1, keepdim=True)
        return -(soft * F.log_softmax(logits, dim=-1)).sum(-1).mean()

    def expectation_loss(self, logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """L1 distance, in units of the bin range, between the expected bin and the target bin.

        An auxiliary term that gives every logit a gradient toward the right region of the range.
        """
        ar = torch.arange(self.config.bins, device=logits.device, dtype=logits.dtype)
        expected = (logits.softmax(-1) * ar).sum(-1)
        return (expected - targets.to(logits.dtype)).abs().mean() / self.config.bins

    # ------------------------------------------------------- policy interface
    def decode(self, logits: torch.Tensor) -> np.ndarray:
        """logits: (N, D, bins) or regress outputs (N, D, 1) -> goals: (N, D) float64."""
        if self.config.family == "regress":
            u = (logits[..., 0].detach().double().cpu().numpy() + 1) / 2
            return self.actions.low + u * (self.actions.high - self.actions.low)
        return self.actions.decode_probs(logits.softmax(-1), self.config.decode_window)

    @torch.no_grad()
    def predict(self, images, instructions: list[str], batch_size: int = 64) -> np.ndarray:
        """Goal joints (N, D) for images (N, H, W, 3) uint8 and their instructions."""
        if not isinstance(images, (np.ndarray, torch.Tensor)):
            raise TypeError(f"images must be a numpy array or tensor, got {type(images).__name__}")
        if len(images) == 0:
            raise ValueError("images: empty batch")
        instructions = check_instructions(instructions, len(images))
        if self.training:  # eval() walks every module (about 1 ms a call here): only when needed
            self.eval()
        out = []
        for i in range(0, len(images), batch_size):
            pixels = self.preprocess(images[i:i + batch_size])
            ids, mask = self.words.encode(list(instructions[i:i + batch_size]))
            out.append(self.decode(self(pixels, ids, mask)))
        return np.concatenate(out).astype(np.float32)

    def select_action(self, observation: dict) -> np.ndarray:
        """One observation dict (``image`` (H, W, 3) uint8, ``instruction`` str) -> goal (D,)."""
        image, instruction, _ = check_observation(observation)
        return self.predict(image[None], [instruction])[0]

    def reset(self) -> None:
        """No recurrent state: one observation, one decision."""
