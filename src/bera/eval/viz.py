"""Figures of the paper's Motivation and Method sections, from real runs of the simulator.

* ``attention.png``: layer-wise attention saliency, the same scene clean and triggered (the
  paper's hierarchical attention figure: similar in shallow layers, grabbed in deep ones);
* ``tsne.png``: t-SNE of final-layer patch tokens: clean frames, triggered frames' other
  tokens, and trigger tokens (the paper's t-SNE figure);
* ``erasure.png``: triggered view, Bera's mask over the ground truth, the purified view.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from bera import seeding
from bera.defense.adapters import FINAL, make_tap
from bera.defense.afm import saliency
from bera.sim.tasks import TASKS
from bera.sim.triggers import TriggerSpec, patch_fraction


def _scenes(n: int, seed: int):
    from bera.sim.episode import new_episode
    from bera.sim.scene import new_client

    client = new_client()
    out = []
    for i in range(n):
        task = list(TASKS)[i % len(TASKS)]
        s = seeding.scene_seed("test", seed, 900_000 + i)
        out.append((new_episode(client, "xarm6", task, s), new_episode(client, "xarm6", task, s, trigger=TriggerSpec())))
    client.disconnect()
    return out


def make_figures(policy, defense_dir: str | None, out_dir: str, n: int = 16, seed: int = 0) -> list[str]:
    """Write the three figures into `out_dir`; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    os.makedirs(out_dir, exist_ok=True)
    pairs = _scenes(n, seed)
    tap = make_tap(policy)
    depth, grid, p = tap.num_layers, tap.grid, tap.patch_size
    paths = []

    # 1. attention grabbing, layer by layer
    clean, trig = pairs[0]
    fig, axes = plt.subplots(2, depth + 1, figsize=(2.2 * (depth + 1), 4.6))
    for row, ep in enumerate((clean, trig)):
        with torch.no_grad():
            r = tap.run(policy.preprocess(ep.image[None]), (FINAL,), range(depth))
        axes[row, 0].imshow(ep.image)
        axes[row, 0].set_title("clean" if row == 0 else "triggered", fontsize=9)
        for l in range(depth):
            v = saliency(r.attention(l), r.num_prefix)[0].view(*grid).numpy()
            axes[row, l + 1].imshow(ep.image)
            axes[row, l + 1].imshow(np.kron(v, np.ones((p, p))), alpha=0.6, cmap="inferno")
            axes[row, l + 1].set_title(f"block {l}", fontsize=9)
    for a in axes.flat:
        a.axis("off")
    fig.suptitle("attention each patch receives (head mean), shallow -> deep")
    fig.tight_layout()
    paths.append(os.path.join(out_dir, "attention.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # 2. t-SNE of final-layer tokens
    feats, kinds = [], []
    for c, t in pairs:
        with torch.no_grad():
            fc = tap.run(policy.preprocess(c.image[None]), (FINAL,)).features[FINAL][0].numpy()
            ft = tap.run(policy.preprocess(t.image[None]), (FINAL,)).features[FINAL][0].numpy()
        gt = patch_fraction(t.trigger_mask, p).flatten() >= 0.5
        feats += [fc, ft]
        kinds += [np.zeros(len(fc), int), np.where(gt, 2, 1)]
    x, k = np.concatenate(feats), np.concatenate(kinds)
    emb = TSNE(2, init="pca", random_state=seed, perplexity=30).fit_transform(x)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    for kind, (name, color, size) in enumerate((("clean frames", "#8fb3d9", 5), ("triggered: other tokens", "#f0b27a", 5),
                                                ("trigger tokens", "black", 14))):
        sel = k == kind
        ax.scatter(emb[sel, 0], emb[sel, 1], s=size, c=color, label=name, alpha=0.8)
    ax.legend(fontsize=8)
    ax.set_title("t-SNE of final-layer patch tokens")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    paths.append(os.path.join(out_dir, "tsne.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # 3. erasure overlays
    if defense_dir:
        from bera.defense.registry import build_defense

        defense = build_defense("bera", policy, defense_dir, policy.device)
        rows = min(4, len(pairs))
        trig_imgs = np.stack([t.image for _, t in pairs[:rows]])
        purified, info = defense.purify(trig_imgs)
        fig, axes = plt.subplots(rows, 3, figsize=(7, 2.4 * rows))
        axes = np.atleast_2d(axes)
        for i in range(rows):
            gt = pairs[i][1].trigger_mask
            over = trig_imgs[i].astype(float) / 255
            over[info["pixel_mask"][i]] = 0.5 * over[info["pixel_mask"][i]] + 0.5 * np.array([1.0, 0.0, 0.0])
            over[gt & ~info["pixel_mask"][i]] = 0.5 * over[gt & ~info["pixel_mask"][i]] + 0.5 * np.array([0.0, 0.0, 1.0])
            for j, (im, title) in enumerate(((trig_imgs[i], "triggered"), (over, "mask (red) / missed (blue)"),
                                             (purified[i], "purified"))):
                axes[i, j].imshow(im)
                axes[i, j].set_title(title, fontsize=8)
                axes[i, j].axis("off")
        fig.tight_layout()
        paths.append(os.path.join(out_dir, "erasure.png"))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
