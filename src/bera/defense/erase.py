"""Trigger-free image reconstruction, the Bera paper's Section "Trigger-Free Image
Reconstruction" (after He et al., "Masked Autoencoders Are Scalable Vision Learners", 2022).

``x_tilde = h_d(f(x), h_e(M ⊙ x))``: a patch encoder h_e embeds the masked image (removed patches
become a learned mask token, as in SimMIM, so any mask shape works), the global embedding
e = f(x) of the frozen policy encoder (its CLS token) joins as an extra token, and a decoder h_d
predicts the pixels of every patch. Trained on clean downstream frames with random masks of 5-25%
of the patches plus contiguous blocks as large as a dilated detection (what inference asks for).
At inference only the masked patches are replaced; every other pixel is kept identical.

Masks follow MAE's convention: ``mask: (N, L), 1 = remove``.
"""

from __future__ import annotations

import math
import numbers
import re
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from timm.models.vision_transformer import Block
from tqdm import tqdm

from bera.artifacts import load_module, save_module
from bera.policies.vla import IMAGE_MEAN, IMAGE_STD, sincos_2d


MAX_DEPTH = 64  # blocks of h_e / h_d; a config beyond it is refused before anything is built
SHAPE_FIELDS = ("dim", "enc_depth", "dec_depth", "heads")  # a reconstructor's shape (parse_shape's dXeYdZ, 4 heads)


@dataclass(frozen=True)
class MAEConfig:
    """Reconstructor shape.

    Args:
        image_size, patch_size: must match the policy's tower.
        dim: token width; enc_depth / dec_depth: blocks of h_e / h_d; heads: attention heads.
            The default is d64e1d1 (:func:`parse_shape`), chosen on val over the zoo's development
            policies in session 31 against the d128e4d2 shipped before (a seventh of its weights:
            triggered frames 2.8x -> 2.3x a bare call at batch 1; docs/results/zoo/session31/).
        global_dim: width of the global embedding e (the policy's token width).
    """

    image_size: int = 128
    patch_size: int = 16
    dim: int = 64
    enc_depth: int = 1
    dec_depth: int = 1
    heads: int = 4
    global_dim: int = 128

    def __post_init__(self) -> None:
        for name in ("image_size", "patch_size", "dim", "enc_depth", "dec_depth", "heads", "global_dim"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"MAEConfig.{name} must be an int >= 1, got {v!r}")
        if max(self.enc_depth, self.dec_depth) > MAX_DEPTH:
            raise ValueError(f"MAEConfig depths must be <= {MAX_DEPTH}, got {self.enc_depth} / {self.dec_depth}")
        if self.image_size % self.patch_size:
            raise ValueError(f"patch size {self.patch_size} must divide the image size {self.image_size}")
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} must be divisible by heads {self.heads}")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def shape(self) -> dict:
        """The fields :func:`parse_shape` spells (``{"dim", "enc_depth", "dec_depth", "heads"}``): what a cache
        key or a cached folder's check compares, never the sizes the policy fixes."""
        return {k: getattr(self, k) for k in SHAPE_FIELDS}


def parse_shape(text: str) -> dict:
    """``"d64e1d1"`` -> ``{"dim": 64, "enc_depth": 1, "dec_depth": 1, "heads": 4}`` (:class:`MAEConfig`
    fields: width X, Y encoder and Z decoder blocks, 4 heads); the default is d64e1d1, d128e4d2 the one shipped before session 31."""
    m = re.fullmatch(r"d(\d+)e(\d+)d(\d+)", text.strip()) if isinstance(text, str) else None
    if not m:
        raise ValueError(f"reconstructor shape {text!r} is not dXeYdZ (width X, Y encoder and Z decoder blocks), e.g. d64e1d1")
    dim, enc, dec = (int(v) for v in m.groups())
    out = {"dim": dim, "enc_depth": enc, "dec_depth": dec, "heads": 4}
    MAEConfig(**out)  # width / depth checks, with their own messages
    return out


class Reconstructor(nn.Module):
    """MAE-style masked-patch reconstructor conditioned on a global embedding.

    Args:
        config: :class:`MAEConfig`.
    """

    def __init__(self, config: MAEConfig):
        super().__init__()
        self.config = c = config
        pdim = c.patch_size ** 2 * 3
        self.patch_embed = nn.Linear(pdim, c.dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, c.dim))
        self.global_proj = nn.Linear(c.global_dim, c.dim)
        self.register_buffer("pos", sincos_2d(c.dim, c.grid)[None], persistent=False)
        self.encoder = nn.ModuleList([Block(c.dim, c.heads, 4.0, qkv_bias=True) for _ in range(c.enc_depth)])
        self.decoder = nn.ModuleList([Block(c.dim, c.heads, 4.0, qkv_bias=True) for _ in range(c.dec_depth)])
        self.norm = nn.LayerNorm(c.dim)
        self.head = nn.Linear(c.dim, pdim)
        nn.init.normal_(self.mask_token, std=0.02)

    def patchify(self, imgs: torch.Tensor) -> torch.Tensor:
        """imgs: (N, 3, H, W) -> x: (N, L, P*P*3)."""
        p, g = self.config.patch_size, self.config.grid
        x = imgs.reshape(imgs.shape[0], 3, g, p, g, p)
        return torch.einsum("nchpwq->nhwpqc", x).reshape(imgs.shape[0], g * g, p * p * 3)

    def unpatchify(self, x: torch.Tensor) -> torch.Tensor:
        """x: (N, L, P*P*3) -> imgs: (N, 3, H, W)."""
        p, g = self.config.patch_size, self.config.grid
        x = x.reshape(x.shape[0], g, g, p, p, 3)
        return torch.einsum("nhwpqc->nchpwq", x).reshape(x.shape[0], 3, g * p, g * p)

    def forward_encoder(self, imgs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """h_e. imgs: (N, 3, H, W) normalized, mask: (N, L) 1 = remove -> g: (N, L, dim)."""
        x = self.patch_embed(self.patchify(imgs))
        m = mask.to(x.dtype).unsqueeze(-1)
        x = x * (1 - m) + self.mask_token * m + self.pos
        for blk in self.encoder:
            x = blk(x)
        return x

    def forward_decoder(self, e: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """h_d. e: (N, global_dim), g: (N, L, dim) -> predicted patches (N, L, P*P*3)."""
        x = torch.cat([self.global_proj(e).unsqueeze(1), g], dim=1)
        for blk in self.decoder:
            x = blk(x)
        return self.head(self.norm(x[:, 1:]))

    def forward(self, imgs: torch.Tensor, e: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """imgs: (N, 3, H, W), e: (N, global_dim), mask: (N, L) -> predicted patches (N, L, P*P*3)."""
        return self.forward_decoder(e, self.forward_encoder(imgs, mask))

    def forward_loss(self, imgs: torch.Tensor, pred: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Mean squared error on the removed patches. imgs: (N, 3, H, W), pred: (N, L, P*P*3), mask: (N, L)."""
        err = ((pred - self.patchify(imgs)) ** 2).mean(-1)
        m = mask.to(err.dtype)
        return (err * m).sum() / m.sum().clamp_min(1.0)

    @torch.no_grad()
    def predict_image(self, imgs: torch.Tensor, e: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The predicted image, every patch the decoder's own (the caller keeps the pixels it
        does not erase). imgs: (N, 3, H, W) normalized, mask: (N, L) 1 = remove -> (N, 3, H, W)."""
        return self.unpatchify(self.forward(imgs, e, mask))

    @torch.no_grad()
    def erase(self, imgs: torch.Tensor, e: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Replace the removed patches, keep every other pixel. imgs: (N, 3, H, W) normalized,
        mask: (N, L) 1 = remove -> (N, 3, H, W) normalized."""
        pred = self.forward(imgs, e, mask)
        m = mask.to(pred.dtype).unsqueeze(-1)
        return self.unpatchify(self.patchify(imgs) * (1 - m) + pred * m)


def random_masks(n: int, grid: int, gen: torch.Generator, lo: float = 0.05, hi: float = 0.25, max_block: int = 4) -> torch.Tensor:
    """Training masks (n, grid*grid), 1 = remove: per image a random 5-25% of patches, a
    contiguous block of up to max_block x max_block patches, or both."""
    L = grid * grid
    out = torch.zeros(n, L, dtype=torch.bool)
    kind = torch.randint(0, 3, (n,), generator=gen)
    for i in range(n):
        if kind[i] in (0, 2):
            k = int(torch.randint(int(lo * L), int(hi * L) + 1, (1,), generator=gen))
            out[i, torch.randperm(L, generator=gen)[:k]] = True
        if kind[i] in (1, 2):
            h, w = (int(v) for v in torch.randint(1, max_block + 1, (2,), generator=gen))
            r, c = int(torch.randint(0, grid - h + 1, (1,), generator=gen)), int(torch.randint(0, grid - w + 1, (1,), generator=gen))
            block = torch.zeros(grid, grid, dtype=torch.bool)
            block[r:r + h, c:c + w] = True
            out[i] |= block.flatten()
    return out


def to_pixels(images: np.ndarray | torch.Tensor, device) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) normalized as the policy sees them."""
    t = torch.as_tensor(images).to(device).permute(0, 3, 1, 2).float().div_(255.0)
    return (t - IMAGE_MEAN) / IMAGE_STD


def to_uint8(pixels: torch.Tensor) -> np.ndarray:
    """(N, 3, H, W) normalized -> (N, H, W, 3) uint8."""
    x = (pixels * IMAGE_STD + IMAGE_MEAN).clamp(0, 1).mul(255).round().byte()
    return x.permute(0, 2, 3, 1).cpu().numpy()


def paste(images: np.ndarray, rec: torch.Tensor, pix: np.ndarray) -> np.ndarray:
    """`images` with the pixels under `pix` taken from `rec`, every other pixel kept.

    images: (N, H, W, 3) uint8, rec: (N, 3, H, W) normalized, pix: (N, H, W) bool, 1 = erased
    -> (N, H, W, 3) uint8. Only the erased pixels are converted (at batch 32 a whole-frame
    conversion and select cost several times the reconstructor's forward)."""
    m = np.asarray(pix, bool)
    out = np.array(images, copy=True)
    vals = rec.permute(0, 2, 3, 1)[torch.from_numpy(m).to(rec.device)]  # (P, 3), frame by frame
    out[m] = (vals * IMAGE_STD + IMAGE_MEAN).clamp(0, 1).mul(255).round().byte().cpu().numpy()
    return out


@dataclass(frozen=True)
class MAETrainConfig:
    epochs: int = 20
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.05
    seed: int = 0


def train_reconstructor(images: np.ndarray, embeddings: torch.Tensor, mae_cfg: MAEConfig, cfg: MAETrainConfig,
                        device="cpu", progress: bool = True,
                        init: Reconstructor | None = None) -> tuple[Reconstructor, dict]:
    """Fit h_e, h_d on clean frames. images: (N, H, W, 3) uint8, embeddings: (N, global_dim).

    `init`: a reconstructor of the same config to start from (fine-tuning; its weights are
    copied, it is not changed)."""
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = Reconstructor(mae_cfg).to(device)
    if init is not None:
        if init.config != mae_cfg:
            raise ValueError(f"init reconstructor has config {init.config}, expected {mae_cfg}")
        model.load_state_dict(init.state_dict())
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.95))
    n = len(images)
    steps = math.ceil(n / cfg.batch_size) * cfg.epochs
    warm = max(1, steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: (s + 1) / warm if s < warm else 0.5 * (1 + math.cos(math.pi * (s - warm) / max(steps - warm, 1))))
    imgs_t = torch.from_numpy(np.asarray(images))
    history, t0 = [], time.perf_counter()
    bar = tqdm(total=steps, desc="mae", unit="step", disable=not progress)
    model.train()
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=gen)
        tot, cnt = 0.0, 0
        for b in range(0, n, cfg.batch_size):
            idx = perm[b:b + cfg.batch_size]
            x = to_pixels(imgs_t[idx], device)
            mask = random_masks(len(idx), mae_cfg.grid, gen).to(device)
            loss = model.forward_loss(x, model(x, embeddings[idx].to(device), mask), mask)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(idx)
            cnt += len(idx)
            bar.update(1)
            bar.set_postfix(loss=f"{tot / cnt:.4f}")
        history.append(tot / cnt)
    bar.close()
    model.eval()
    return model, {"loss_history": history, "train_seconds": time.perf_counter() - t0, "frames": n, **asdict(cfg)}


def save_reconstructor(model: Reconstructor, folder: str, meta: dict) -> None:
    save_module(model, folder, "mae", "bera-mae", model.config, meta)


def load_reconstructor(folder: str, device="cpu") -> tuple[Reconstructor, dict]:
    return load_module(folder, "mae", "bera-mae", lambda c: Reconstructor(MAEConfig(**c)), "reconstructor", device)
