"""A small denoising diffusion model trained locally on clean frames (for ZIP and SampDetox).

Ho, Jain and Abbeel, "Denoising Diffusion Probabilistic Models" (2020), sampled with DDIM
(Song, Meng and Ermon, 2021). The ZIP and SampDetox papers use large pretrained diffusion
models; nothing may be downloaded here, so this one is trained on the clean downstream frames:
a UNet over a 2x2 pixel-unshuffled frame (64 x 64 x 12, so no detail is lost), four
resolutions (64 -> 8), one residual block per level, no attention, ~0.8 M parameters, epsilon-prediction, a linear beta schedule over T = 1000 steps. Its size and
training steps are written into its JSON.

Images are in the policy's normalization, [-1, 1]. Masks are ``(N, 1, H, W)``, 1 = regenerate.
"""

from __future__ import annotations

import math
import numbers
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from bera.artifacts import load_module, save_module


@dataclass(frozen=True)
class DiffusionConfig:
    """UNet and schedule.

    Args:
        image_size: side of the square frames.
        base: channels at full resolution (x1, x2, x3, x4 going down).
        steps: diffusion steps T.
        beta_start, beta_end: linear noise schedule.
    """

    image_size: int = 128
    base: int = 32
    steps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02

    def __post_init__(self) -> None:
        for name, hi in (("image_size", 4096), ("base", 4096), ("steps", 100_000)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not 1 <= v <= hi:
                raise ValueError(f"DiffusionConfig.{name} must be an int in [1, {hi}], got {v!r}")
        if self.image_size % 16:
            raise ValueError(f"image size must be divisible by 16, got {self.image_size}")
        if not 0 < self.beta_start < self.beta_end < 1:
            raise ValueError("need 0 < beta_start < beta_end < 1")


def _time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / half)
    a = t.float()[:, None] * freqs[None]
    return torch.cat([a.sin(), a.cos()], dim=1)


class _Res(nn.Module):
    def __init__(self, cin: int, cout: int, tdim: int):
        super().__init__()
        self.n1, self.c1 = nn.GroupNorm(8, cin), nn.Conv2d(cin, cout, 3, padding=1)
        self.t = nn.Linear(tdim, cout)
        self.n2, self.c2 = nn.GroupNorm(8, cout), nn.Conv2d(cout, cout, 3, padding=1)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, temb):
        h = self.c1(F.silu(self.n1(x))) + self.t(temb)[:, :, None, None]
        h = self.c2(F.silu(self.n2(h)))
        return h + self.skip(x)


class UNet(nn.Module):
    """eps_theta(x_t, t). x: (N, 3, H, W), t: (N,) -> (N, 3, H, W)."""

    def __init__(self, base: int = 24):
        super().__init__()
        ch = [base, base * 2, base * 3, base * 4]
        tdim = base * 4
        self.tmlp = nn.Sequential(nn.Linear(base, tdim), nn.SiLU(), nn.Linear(tdim, tdim))
        self.base = base
        self.inc = nn.Conv2d(12, ch[0], 3, padding=1)  # after a 2x2 pixel unshuffle: full detail, quarter area
        self.down = nn.ModuleList([_Res(ch[i], ch[i + 1], tdim) for i in range(3)])
        self.mid = _Res(ch[3], ch[3], tdim)
        self.up = nn.ModuleList([_Res(ch[i + 1] + ch[i + 1], ch[i], tdim) for i in reversed(range(3))])
        self.out = nn.Sequential(nn.GroupNorm(8, ch[0]), nn.SiLU(), nn.Conv2d(ch[0], 12, 3, padding=1))

    def forward(self, x, t):
        temb = self.tmlp(_time_embedding(t, self.base))
        h = self.inc(F.pixel_unshuffle(x, 2))
        skips = []
        for blk in self.down:
            h = blk(h, temb)
            skips.append(h)
            h = F.avg_pool2d(h, 2)
        h = self.mid(h, temb)
        for blk in self.up:
            h = F.interpolate(h, scale_factor=2, mode="nearest")
            h = blk(torch.cat([h, skips.pop()], dim=1), temb)
        return F.pixel_shuffle(self.out(h), 2)


class Diffusion(nn.Module):
    """DDPM training and DDIM sampling around a :class:`UNet`.

    Args:
        config: :class:`DiffusionConfig`.
    """

    def __init__(self, config: DiffusionConfig | None = None):
        super().__init__()
        self.config = c = config or DiffusionConfig()
        self.net = UNet(c.base)
        betas = torch.linspace(c.beta_start, c.beta_end, c.steps, dtype=torch.float64)
        self.register_buffer("abar", torch.cumprod(1 - betas, 0).float(), persistent=False)

    def q_sample(self, x0, t, noise):
        """x0: (N, 3, H, W), t: (N,) -> x_t."""
        a = self.abar[t].view(-1, 1, 1, 1)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def loss(self, x0, gen: torch.Generator | None = None):
        t = torch.randint(0, self.config.steps, (len(x0),), generator=gen).to(x0.device)
        noise = torch.randn(x0.shape, generator=gen).to(x0.device)
        return F.mse_loss(self.net(self.q_sample(x0, t, noise), t), noise)

    @torch.no_grad()
    def restore(self, x_start, t_start: int, n_steps: int = 10, gen: torch.Generator | None = None,
                consistency=None, known=None, mask=None):
        """Noise `x_start` (N, 3, H, W) to step `t_start`, then DDIM back to a clean image.

        Args:
            consistency: optional x0 -> x0 map applied to every x0 estimate (ZIP's data term).
            known, mask: optional (N, 3, H, W) image and (N, 1, H, W) mask, 1 = regenerate;
                outside the mask every step is pinned to the known image noised to that step
                (SampDetox's local regeneration).
        """
        if not 0 < t_start < self.config.steps:
            raise ValueError(f"t_start must be in (0, {self.config.steps}), got {t_start}")
        ts = np.linspace(t_start, 0, n_steps + 1).round().astype(int)
        noise = torch.randn(x_start.shape, generator=gen).to(x_start.device)
        x = self.q_sample(x_start, torch.full((len(x_start),), int(ts[0]), device=x_start.device), noise)
        for t, t_next in zip(ts[:-1], ts[1:]):
            a, a_next = self.abar[t], self.abar[t_next] if t_next > 0 else torch.tensor(1.0)
            eps = self.net(x, torch.full((len(x),), int(t), device=x.device))
            x0 = ((x - (1 - a).sqrt() * eps) / a.sqrt()).clamp(-1, 1)
            if consistency is not None:
                x0 = consistency(x0).clamp(-1, 1)
            x = a_next.sqrt() * x0 + (1 - a_next).sqrt() * eps
            if known is not None:
                pinned = self.q_sample(known, torch.full((len(x),), int(t_next), device=x.device), noise) if t_next > 0 else known
                x = mask * x + (1 - mask) * pinned
        return x


def train_diffusion(images: np.ndarray, config: DiffusionConfig, minutes: float = 12.0, batch_size: int = 16,
                    lr: float = 2e-4, seed: int = 0, device="cpu", progress: bool = True) -> tuple[Diffusion, dict]:
    """Train on clean frames (N, H, W, 3) uint8 for a wall-clock budget of `minutes`."""
    from bera.defense.erase import to_pixels

    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = Diffusion(config).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    imgs = torch.from_numpy(np.asarray(images))
    t0, step, losses = time.perf_counter(), 0, []
    bar = tqdm(desc="diffusion", unit="step", disable=not progress)
    model.train()
    while time.perf_counter() - t0 < minutes * 60:
        idx = torch.randint(0, len(imgs), (batch_size,), generator=gen)
        x = to_pixels(imgs[idx], device)
        loss = model.loss(x, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        step += 1
        bar.update(1)
        if step % 20 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-100:]):.4f}")
    bar.close()
    model.eval()
    n_params = sum(p.numel() for p in model.parameters())
    return model, {"steps": step, "batch_size": batch_size, "frames": int(len(images)), "parameters": int(n_params),
                   "seconds": time.perf_counter() - t0, "final_loss": float(np.mean(losses[-100:])), "config": asdict(config)}


def save_diffusion(model: Diffusion, folder: str, meta: dict) -> None:
    save_module(model, folder, "diffusion", "bera-diffusion", model.config, meta)


def load_diffusion(folder: str, device="cpu") -> tuple[Diffusion, dict]:
    return load_module(folder, "diffusion", "bera-diffusion", lambda c: Diffusion(DiffusionConfig(**c)), "diffusion model",
                       device)
