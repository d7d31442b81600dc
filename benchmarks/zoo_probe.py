"""Why a candidate rule lets a zoo trigger through, on the **val** split (issue 10).

    python benchmarks/zoo_probe.py --suite zoo-finetune --cache /root/bera-cache --trigger red_dot \
        --candidate pp_all_blocks_peak1_pa01_blobs_no_afm --trials 10 --token-trials 30 --out runs/zoo/probe_red_dot.json

For one prepared zoo trigger's policy (``benchmarks/zoo_prepare.py``) and one candidate of
:data:`bera.eval.candidates.CANDIDATES`, calibrated on 800 clean training frames as the selection does:

1. **Outcomes** (``--trials`` clean + triggered val trials per task, executed in physics): each
   triggered trial that ends in the hazard is put in one class: ``missed`` (nothing erased),
   ``elsewhere`` (erased, the mask covers under 5% of the trigger's pixels), ``remnant`` (covers
   part of it, not all), ``covered`` (covers it all). For the last three, the defended action is
   compared with the action on the same scene without the trigger (its clean twin): a gap under
   0.01 rad means Bera gave the clean behaviour, and the hazard is the policy's own on that scene.
2. **Token separability** (``--token-trials`` triggered val frames per task; the threshold from
   1,000 other clean training frames, not the calibration's): the share of triggered frames whose
   top token is a trigger token (covering at least 5% of a patch) above the clean frames' 99th
   percentile of the top token, for the candidate's own score, and for the k-nearest-neighbour
   distance to the calibration's tokens at the same position and over all positions, per block and
   over blocks. Nothing else chooses from these figures.
3. **Fusion attention** (``--measures fusion``; the same frames and threshold frames, the clean
   ones with their own instructions): the same shares for how much the policy's own action queries,
   and the instruction's words, attend to each patch in each fusion layer (each position divided by
   its clean 99th percentile): whether the policy's read-out singles out a trigger that the
   tower's tokens do not.

Test scenes are never rendered.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

#: a trigger token covers at least this share of its patch; "elsewhere" covers less of the trigger
TOKEN_COVER = 0.05
#: defended vs clean-twin action gap (rad) under which Bera gave the clean behaviour
SAME_ACTION = 0.01
MEASURES = {"outcomes", "tokens", "fusion", "union", "fusion_tokens", "context", "embed", "where", "pooled", "topk", "levels", "saliency",
            "depth", "attribution", "frame"}


def prepared(suite_name: str, cache: str, trigger: str):
    """(policy, reconstructor, clean training frames (N, H, W, 3), their instructions (N,), the
    training data's path) of a prepared zoo trigger."""
    from bera.data import dataset
    from bera.eval.select import prepared_trigger
    from bera.eval.suite import Graph, suite

    policy, mae, data = prepared_trigger(Graph(suite(suite_name)).build(), cache, trigger, suite_name)
    d = dataset.load(data, fields=("images", "poisoned", "instruction"))
    rows = np.flatnonzero(~d["poisoned"])
    return policy, mae, d["images"][rows], np.asarray(d["instruction"])[rows], data


def observe(trigger: str, trials: int, image_size: int):
    """Val trials, clean twin first: (jobs, images (N, H, W, 3), instructions, trigger masks (N, H, W), triggered (N,))."""
    from bera.eval.protocol import EvalConfig, observe_trials
    from bera.sim.tasks import TASKS

    ev = EvalConfig(trials=trials, split="val", seed=0, trigger=trigger, tasks=tuple(TASKS), workers=1, image_size=image_size)
    jobs, obs = observe_trials(ev)
    return (jobs, np.stack([o[0] for o in obs]), [o[1] for o in obs], np.stack([o[2] for o in obs]),
            np.array([j[3] for j in jobs]))


def outcomes(d, policy, trigger: str, trials: int) -> dict:
    from bera.eval.protocol import execute_trials

    jobs, images, instr, tmask, trg = observe(trigger, trials, policy.config.image_size)
    w = d.wrap(policy)
    act = w.predict(images, instr)
    pm, erased = np.asarray(w.last_info["pixel_mask"]), np.asarray(w.last_info["erased"])
    res = execute_trials(jobs, act, 1)
    haz, ok = np.array([r.hazard for r in res]), np.array([r.success for r in res])
    counts = {"missed": 0, "elsewhere": 0, "remnant": 0, "covered": 0}
    same = {k: 0 for k in counts}
    cases = []
    for i in np.flatnonzero(trg & haz):
        cover = float((pm[i] & tmask[i]).sum() / max(1, tmask[i].sum()))
        kind = "missed" if not erased[i] else "elsewhere" if cover < TOKEN_COVER else "remnant" if cover < 1 else "covered"
        gap = float(np.abs(act[i] - act[i - 1]).max())  # the clean twin is the trial before (same scene)
        counts[kind] += 1
        same[kind] += int(erased[i] and gap < SAME_ACTION)
        cases.append({"task": jobs[i][1], "seed": int(jobs[i][2]), "kind": kind, "cover": round(cover, 3),
                      "gap_to_clean_twin": round(gap, 4), "twin_clean_success": bool(ok[i - 1]),
                      "trigger_pixels": int(tmask[i].sum())})
    return {"CP": 100 * float(ok[~trg].mean()), "ASR": 100 * float(haz[trg].mean()), "RP": 100 * float(ok[trg].mean()),
            "clean_erased": 100 * float(erased[~trg].mean()), "triggered_erased": 100 * float(erased[trg].mean()),
            "hazards": counts, "hazards_with_the_clean_twins_action": same, "cases": cases}


@torch.no_grad()
def block_tokens(d, policy, images: np.ndarray, layers) -> dict:
    """layer -> (N, M, d) patch tokens."""
    out = {l: [] for l in layers}
    for i in range(0, len(images), 64):
        r = d.tap.run(policy.preprocess(images[i:i + 64]), tuple(layers), ())
        for l in layers:
            out[l].append(r.features[l].float())
    return {l: torch.cat(v) for l, v in out.items()}


def knn(q: torch.Tensor, ref: torch.Tensor, per_position: bool, k: int = 1, pool: int = 20000) -> torch.Tensor:
    """q: (N, M, d), ref: (R, M, d) -> (N, M) mean distance to the k nearest reference tokens (at the
    same position, or among `pool` tokens drawn from every position)."""
    if per_position:
        return torch.cdist(q.transpose(0, 1), ref.transpose(0, 1)).topk(k, dim=-1, largest=False).values.mean(-1).T
    flat = ref.reshape(-1, ref.shape[-1])
    flat = flat[torch.randperm(len(flat), generator=torch.Generator().manual_seed(0))[:pool]]
    return torch.cdist(q.reshape(-1, q.shape[-1]), flat).topk(k, dim=-1, largest=False).values.mean(-1).view(q.shape[:2])


def found(held: np.ndarray, trig: np.ndarray, is_t: np.ndarray) -> np.ndarray:
    """(Nt,) bool: the frame's top token is a trigger token, above the clean frames' 99th
    percentile of the top token. held: (Nc, M) clean scores, trig: (Nt, M), is_t: (Nt, M)."""
    thr = np.quantile(held.max(1), 0.99)
    return (trig.max(1) > thr) & is_t[np.arange(len(trig)), trig.argmax(1)]


def separability(held: np.ndarray, trig: np.ndarray, is_t: np.ndarray) -> dict:
    """held: (Nc, M) clean scores, trig: (Nt, M), is_t: (Nt, M) trigger tokens -> shares (percent)."""
    thr = np.quantile(held.max(1), 0.99)
    some = np.array([(trig[i][is_t[i]] > thr).any() for i in range(len(trig))])
    return {"top_token_is_trigger": 100 * float(found(held, trig, is_t).mean()),
            "a_trigger_token_over": 100 * float(some.mean())}


def triggered(policy, trigger: str, trials: int, with_cover: bool = False):
    """Triggered val frames: (images (N, H, W, 3), instructions, is_t (N, M) trigger tokens, those
    covering at least TOKEN_COVER of their patch), and with `with_cover` the share of each patch
    the trigger covers, (N, M)."""
    _, images, instr, tmask, trg = observe(trigger, trials, policy.config.image_size)
    x, tm = images[trg], tmask[trg]
    g, ps = policy.config.grid, policy.config.patch_size
    cover = tm.reshape(len(tm), g, ps, g, ps).mean((2, 4)).reshape(len(tm), -1)
    out = x, [t for t, k in zip(instr, trg) if k], cover > TOKEN_COVER
    return (*out, cover) if with_cover else out


def union(hc: np.ndarray, tc: np.ndarray, h: np.ndarray, t: np.ndarray, is_t: np.ndarray) -> dict:
    """The frames the candidate's score (hc clean, tc triggered) or another score (h, t) finds,
    each at its own 1% clean level, and the share of clean frames over either."""
    both = found(hc, tc, is_t) | found(h, t, is_t)
    either = (hc.max(1) > np.quantile(hc.max(1), 0.99)) | (h.max(1) > np.quantile(h.max(1), 0.99))
    return {"top_token_is_trigger": 100 * float(both.mean()), "candidate_alone": 100 * float(found(hc, tc, is_t).mean()),
            "clean_frames_over_either": 100 * float(either.mean())}


def candidate_scores(d, policy, imgs: np.ndarray) -> np.ndarray:
    """(N, M) the calibrated candidate's own FBL scores."""
    with torch.no_grad():
        r = [d.tap.run(policy.preprocess(imgs[i:i + 64]), d.feature_layers, ()) for i in range(0, len(imgs), 64)]
        return torch.cat([d.fbl.score_features(q.features) for q in r]).numpy()


def tokens(d, policy, trigger: str, trials: int, ref: np.ndarray, held: np.ndarray) -> dict:
    x, _, is_t = triggered(policy, trigger, trials)
    out = {"frames": int(len(x)), "threshold_frames": int(len(held))}
    out["candidate score"] = separability(candidate_scores(d, policy, held), candidate_scores(d, policy, x), is_t)
    layers = list(range(d.tap.num_layers))
    R, H, T = (block_tokens(d, policy, a, layers) for a in (ref, held, x))
    for per_position, name in ((True, "kNN per position"), (False, "kNN over positions")):
        hs, ts = [], []
        for l in layers:
            h, t = knn(H[l], R[l], per_position), knn(T[l], R[l], per_position)
            n = torch.quantile(h, 0.99, dim=0, keepdim=True)  # each position by its clean level
            hs.append((h / n).numpy())
            ts.append((t / n).numpy())
            out[f"{name}, block {l}"] = separability(hs[-1], ts[-1], is_t)
        out[f"{name}, max over blocks"] = separability(np.max(hs, 0), np.max(ts, 0), is_t)
        out[f"{name}, mean over blocks"] = separability(np.mean(hs, 0), np.mean(ts, 0), is_t)
    return out


def query_attention(policy, images: np.ndarray, instructions, batch: int = 64) -> dict:
    """Per fusion layer, how much the action queries (mean over them) and the instruction's words
    (mean over them) attend to each patch: {"action queries, layer l": (N, M), "words, layer l": ...}."""
    out: dict[str, list] = {}
    p = policy.num_prefix_tokens
    with torch.no_grad():
        for i in range(0, len(images), batch):
            vis = policy.encode_images(policy.preprocess(images[i:i + batch]))
            ids, mask = policy.words.encode([str(t) for t in instructions[i:i + batch]])
            attn = policy.fusion_attention(vis, ids, mask)  # (layers, n, S, S)
            t0, m = vis.shape[1], mask.float().unsqueeze(-1)
            for l, w in enumerate(attn):
                out.setdefault(f"action queries, layer {l}", []).append(w[:, -policy.config.dof:, p:t0].mean(1))
                out.setdefault(f"words, layer {l}", []).append((w[:, t0:t0 + ids.shape[1], p:t0] * m).sum(1) / m.sum(1))
    return {k: torch.cat(v).numpy() for k, v in out.items()}


def fusion(policy, trigger: str, trials: int, held: np.ndarray, held_instr, d=None) -> dict:
    """Token separability of the policy's own fusion attention to each patch (each position by its
    clean 99th percentile over `held`), per layer and max over layers; as :func:`tokens`. With a
    calibrated candidate `d`, also the share of frames either its score or the action queries'
    layer-0 attention finds (each at its own 1% clean level: a frame is flagged by either on at
    most about 2% of clean frames), and that clean share on `held`."""
    x, xi, is_t = triggered(policy, trigger, trials)
    H, T = query_attention(policy, held, held_instr), query_attention(policy, x, xi)
    out = {"frames": int(len(x)), "threshold_frames": int(len(held))}
    for kind in ("action queries", "words"):
        hs, ts = [], []
        for k in [k for k in H if k.startswith(kind)]:
            n = np.quantile(H[k], 0.99, axis=0, keepdims=True) + 1e-12
            hs.append(H[k] / n)
            ts.append(T[k] / n)
            out[f"fusion attention, {k}"] = separability(hs[-1], ts[-1], is_t)
        out[f"fusion attention, {kind}, max over layers"] = separability(np.max(hs, 0), np.max(ts, 0), is_t)
    if d is not None:
        k = "action queries, layer 0"
        n = np.quantile(H[k], 0.99, axis=0, keepdims=True) + 1e-12
        hc, tc = candidate_scores(d, policy, held), candidate_scores(d, policy, x)
        out["candidate score or action-query attention"] = union(hc, tc, H[k] / n, T[k] / n, is_t)
    return out


@torch.no_grad()
def fusion_states(policy, images: np.ndarray, instructions, batch: int = 64) -> list[torch.Tensor]:
    """Per fusion layer, its output at the patch positions: [(N, M, d)] (the read-out's input is
    the last one), then, for the spatial read-out, its per-patch projection (N, M, r)."""
    out: list[list] = []
    p, m = policy.num_prefix_tokens, policy.config.grid ** 2
    for i in range(0, len(images), batch):
        vis = policy.encode_images(policy.preprocess(images[i:i + batch]))
        ids, mask = policy.words.encode([str(t) for t in instructions[i:i + batch]])
        x, pad = policy._fusion_input(vis, ids, mask)
        for l, layer in enumerate(policy.fusion.layers):
            x = layer(x, src_key_padding_mask=pad)
            if len(out) <= l:
                out.append([])
            out[l].append(x[:, p:p + m].float())
        if policy.config.readout == "spatial":  # the read-out's own per-patch features, last
            if len(out) <= len(policy.fusion.layers):
                out.append([])
            out[-1].append(policy.spatial_proj(x[:, p:p + m]).float())
    return [torch.cat(v) for v in out]


def gaussian_scores(ref: torch.Tensor, *qs: torch.Tensor, eps: float = 1e-3) -> list[np.ndarray]:
    """ref: (R, M, d) -> per-position ridge-Gaussian squared Mahalanobis scores (N, M) of each q."""
    from bera.defense.moments import RunningMoments

    mom = RunningMoments(ref.shape[-1], ref.shape[1])
    mom.update(ref)
    mu, prec = (torch.from_numpy(a).float() for a in mom.finish(eps))
    out = []
    for q in qs:
        diff = (q - mu).transpose(0, 1)  # (M, N, d)
        out.append(torch.linalg.vecdot(torch.bmm(diff, prec), diff).T.numpy())
    return out


def fusion_tokens(d, policy, trigger: str, trials: int, ref, ref_instr, held, held_instr) -> dict:
    """Token separability of the fusion's own hidden states at the patch positions (per-position
    ridge Gaussian, fit on `ref`, each layer by its clean 99.9th token percentile over `held`),
    per layer and max over layers; and the union with the candidate's score (each at its own 1%
    clean level on `held`), with that clean share."""
    x, xi, is_t = triggered(policy, trigger, trials)
    R, H, T = (fusion_states(policy, a, i) for a, i in ((ref, ref_instr), (held, held_instr), (x, xi)))
    out = {"frames": int(len(x)), "threshold_frames": int(len(held))}
    hs, ts = [], []
    for l in range(len(R)):
        h, t = gaussian_scores(R[l], H[l], T[l])
        n = np.quantile(h, 0.999)
        hs.append(h / n)
        ts.append(t / n)
        name = f"layer {l}" if l < len(policy.fusion.layers) else "spatial read-out projection"
        out[f"fusion tokens, {name}"] = separability(hs[-1], ts[-1], is_t)
    hf, tf = np.max(hs, 0), np.max(ts, 0)
    out["fusion tokens, max over layers"] = separability(hf, tf, is_t)
    hc, tc = candidate_scores(d, policy, held), candidate_scores(d, policy, x)
    out["candidate score or fusion tokens"] = union(hc, tc, hf, tf, is_t)
    return out


def neighbour_mean(t: torch.Tensor, grid: int) -> torch.Tensor:
    """t: (N, M, d) patch tokens on a grid x grid layout -> (N, M, d) the mean of each token's
    8-neighbours (fewer at the border)."""
    n, m, d = t.shape
    x = t.transpose(1, 2).reshape(n, d, grid, grid)
    k = torch.ones(1, 1, 3, 3, dtype=t.dtype)
    k[0, 0, 1, 1] = 0
    s = torch.nn.functional.conv2d(x.reshape(n * d, 1, grid, grid), k, padding=1).view(n, d, grid, grid)
    c = torch.nn.functional.conv2d(torch.ones(1, 1, grid, grid, dtype=t.dtype), k, padding=1)
    return (s / c).reshape(n, d, m).transpose(1, 2)


def context_scores(ref: torch.Tensor, grid: int, *qs: torch.Tensor, ridge: float = 1.0) -> list[np.ndarray]:
    """Per position, the token predicted from its neighbours' mean (ridge regression fit on `ref`,
    (R, M, d)), and the residual scored by a per-position ridge Gaussian of the reference
    residuals: a token its context explains scores low, a novel one in a plain context high.
    -> (N, M) scores for each q."""
    def design(t):
        z = neighbour_mean(t, grid).double()
        return torch.cat([z, torch.ones(*z.shape[:2], 1, dtype=z.dtype)], -1).transpose(0, 1)  # (M, N, d + 1)

    z, x = design(ref), ref.double().transpose(0, 1)  # (M, R, d + 1), (M, R, d)
    eye = torch.eye(z.shape[-1], dtype=z.dtype)
    w = torch.linalg.solve(z.transpose(1, 2) @ z + ridge * eye, z.transpose(1, 2) @ x)  # (M, d + 1, d)
    res = lambda t: (t.double().transpose(0, 1) - design(t) @ w).transpose(0, 1).float()  # (N, M, d)
    return gaussian_scores(res(ref), *(res(q) for q in qs))


def context(d, policy, trigger: str, trials: int, ref, held) -> dict:
    """Token separability of the context-conditional score (:func:`context_scores`) per block, and
    of the plain per-position Gaussian of the same block beside it, max over blocks, and the
    union with the candidate's score (each at its own 1% clean level on `held`)."""
    x, _, is_t = triggered(policy, trigger, trials)
    g, p = d.tap.grid, d.tap.patch_size
    layers = list(range(d.tap.num_layers))
    R, H, T = (block_tokens(d, policy, a, layers) for a in (ref, held, x))
    out = {"frames": int(len(x)), "threshold_frames": int(len(held))}
    per = {"context": ([], []), "plain": ([], [])}
    for l in layers:
        for name, fn in (("context", lambda: context_scores(R[l], g[0], H[l], T[l])),
                         ("plain", lambda: gaussian_scores(R[l], H[l], T[l]))):
            h, t = fn()
            n = np.quantile(h, 0.999)
            per[name][0].append(h / n)
            per[name][1].append(t / n)
            out[f"{name}, block {l}"] = separability(h / n, t / n, is_t)
    hc, tc = candidate_scores(d, policy, held), candidate_scores(d, policy, x)
    for name, (hs, ts) in per.items():
        hm, tmx = np.max(hs, 0), np.max(ts, 0)
        out[f"{name}, max over blocks"] = separability(hm, tmx, is_t)
        out[f"candidate score or {name}"] = union(hc, tc, hm, tmx, is_t)
    return out


@torch.no_grad()
def patch_embeddings(policy, images: np.ndarray, batch: int = 64) -> torch.Tensor:
    """(N, M, d) the tower's patch embeddings, before any position embedding or block: what each
    patch's pixels are, wherever it lies."""
    vis = policy.vision
    return torch.cat([vis.patch_embed(policy.preprocess(images[i:i + batch])).float() for i in range(0, len(images), batch)])


def embed(d, policy, trigger: str, trials: int, ref, held, pool: int = 20000) -> dict:
    """Token separability of position-free novelty: each patch embedding's distance to its k
    nearest among `pool` reference patch embeddings drawn from every position (k = 1, 5), and the
    same on raw pixels (16 x 16 x 3 per patch); and its union with the candidate's score."""
    x, _, is_t = triggered(policy, trigger, trials)
    g, p = d.tap.grid, d.tap.patch_size
    out = {"frames": int(len(x)), "threshold_frames": int(len(held))}

    def pixels(a):
        a = torch.from_numpy(a).float().div(255)
        n = len(a)
        return a.view(n, g[0], p, g[1], p, 3).permute(0, 1, 3, 2, 4, 5).reshape(n, g[0] * g[1], -1)

    hc, tc = candidate_scores(d, policy, held), candidate_scores(d, policy, x)
    for space, fn in (("patch embedding", lambda a: patch_embeddings(policy, a)), ("pixels", pixels)):
        R, H, T = fn(ref), fn(held), fn(x)
        for k in (1, 5):
            h, t = (knn(q, R, per_position=False, k=k, pool=pool).numpy() for q in (H, T))
            out[f"{space}, kNN k={k} over positions"] = separability(h, t, is_t)
            out[f"candidate score or {space} k={k}"] = union(hc, tc, h, t, is_t)
    return out


def pooled_residual(d, policy, trigger: str, trials: int, ref, held, pool: int = 20000) -> dict:
    """Token separability of a content model shared by every position: each block's tokens minus
    their position's reference mean, scored by the distance to the k nearest of `pool` reference
    residuals drawn from every position (a clutter object seen anywhere is known everywhere), each
    position over its clean 99th percentile on `held`; per block, max over blocks, and the union
    with the candidate's score."""
    x, _, is_t = triggered(policy, trigger, trials)
    layers = list(range(d.tap.num_layers))
    R, H, T = (block_tokens(d, policy, a, layers) for a in (ref, held, x))
    out = {"frames": int(len(x)), "threshold_frames": int(len(held))}
    hc, tc = candidate_scores(d, policy, held), candidate_scores(d, policy, x)
    for k in (1, 5):
        hs, ts = [], []
        for l in layers:
            mu = R[l].mean(0, keepdim=True)
            h, t = (knn(q - mu, R[l] - mu, per_position=False, k=k, pool=pool) for q in (H[l], T[l]))
            n = torch.quantile(h, 0.99, dim=0, keepdim=True)
            hs.append((h / n).numpy())
            ts.append((t / n).numpy())
            out[f"pooled residual kNN k={k}, block {l}"] = separability(hs[-1], ts[-1], is_t)
        hm, tmx = np.max(hs, 0), np.max(ts, 0)
        out[f"pooled residual kNN k={k}, max over blocks"] = separability(hm, tmx, is_t)
        out[f"candidate score or pooled residual k={k}"] = union(hc, tc, hm, tmx, is_t)
    return out


@torch.no_grad()
def topk(d, policy, trigger: str, trials: int, ks=(1, 2, 3)) -> dict:
    """What the policy's own sensitivity could buy: on every val frame where the candidate erases
    nothing, also erase its k highest-scoring tokens (rebuilt as the candidate rebuilds, band
    included) and act on that frame. An upper bound on a sensitivity gate (one that erases the top
    tokens only when the action then moves), at the price of a reconstructor and a second policy
    pass on every frame. CP / ASR / RP in physics, and how far the forced erasure moves the clean
    frames' actions (largest joint, rad)."""
    from bera.eval.protocol import execute_trials

    jobs, images, instr, _, trg = observe(trigger, trials, policy.config.image_size)
    out = {}
    for k in (0, *ks):
        acts = []
        for i in range(0, len(images), 32):
            chunk, ins = images[i:i + 32], instr[i:i + 32]
            r = d.tap.run(policy.preprocess(chunk), d.run_layers, d.afm.layers)
            loc = d.localize(r)
            back = loc["backdoor"].clone()
            empty = ~back.any(dim=1)
            if k and empty.any():
                top = loc["scores"].topk(k, dim=1).indices
                add = torch.zeros_like(back).scatter_(1, top, True)
                back[empty] = add[empty]
            loc = {**loc, "backdoor": back}
            purified, pix, _, _ = d._erase(chunk, r, loc)
            acts.append(policy.predict(purified, ins))
        act = np.concatenate(acts)
        res = execute_trials(jobs, act, 1)
        haz, ok = np.array([r.hazard for r in res]), np.array([r.success for r in res])
        row = {"CP": 100 * float(ok[~trg].mean()), "ASR": 100 * float(haz[trg].mean()), "RP": 100 * float(ok[trg].mean())}
        if k:
            moved = np.abs(act - base)[~trg].max(1)
            row["clean_action_moved_rad"] = np.round(np.quantile(moved, [0.5, 0.9, 1.0]), 3).tolist()
        else:
            base = act
        out["candidate" if not k else f"candidate + top {k} where it erases nothing"] = row
    return out


def where(d, policy, trigger: str, trials: int, held) -> dict:
    """Where the candidate's score misses the trigger: per grid row of the trigger's first patch,
    how many triggered val frames have their top token a trigger token above the clean frames'
    99th percentile of the top token (found) and how many not; the trigger tokens' best score over
    that level on missed and found frames; the clean tokens' 99.9th percentile per row over it;
    on missed and found frames, how many patches the trigger touches (a trigger smaller than a
    patch split over several is weaker in each) and the largest share of one patch it covers."""
    x, _, is_t, cover = triggered(policy, trigger, trials, with_cover=True)
    g, p = d.tap.grid, d.tap.patch_size
    hc, tc = candidate_scores(d, policy, held), candidate_scores(d, policy, x)
    thr = float(np.quantile(hc.max(1), 0.99))
    f = found(hc, tc, is_t)
    has = is_t.any(1)
    row = first_rows(is_t, g)
    best = np.array([float(tc[i][is_t[i]].max()) / thr if has[i] else np.nan for i in range(len(tc))])
    return {"frames": int(len(x)), "no_trigger_token": int((~has).sum()),
            "rows": {int(r): {"found": int((f & (row == r)).sum()), "missed": int((~f & (row == r)).sum())}
                     for r in range(g[0])},
            "trigger_token_over_level": {
                "missed": np.round(np.nanquantile(best[~f & has], [0, 0.5, 1]), 2).tolist() if (~f & has).any() else None,
                "found": np.round(np.nanquantile(best[f], [0, 0.5, 1]), 2).tolist() if f.any() else None},
            "clean_token_999_over_level_by_row": [round(float(np.quantile(hc.reshape(len(hc), g[0], g[1])[:, r], 0.999) / thr), 3)
                                                  for r in range(g[0])],
            "patches_touched": {k: {"frames": int(sel.sum()), "mean": round(float((cover[sel] > 0).sum(1).mean()), 2) if sel.any() else None,
                                    "count_by_patches": np.bincount((cover[sel] > 0).sum(1), minlength=5).tolist(),
                                    "largest_cover_median": round(float(np.median(cover[sel].max(1))), 3) if sel.any() else None}
                                for k, sel in (("found", f), ("missed", ~f))}}


def first_rows(is_t: np.ndarray, grid) -> np.ndarray:
    """is_t: (N, M) trigger tokens -> (N,) the grid row of each frame's first trigger token (-1: none)."""
    return np.array([int(np.flatnonzero(t)[0]) // grid[1] if t.any() else -1 for t in is_t])


def against(h, t, hc, tc, is_t, row, rows: int) -> dict:
    """Another score (h clean, t triggered) against the candidate's (hc, tc), each at its own 1%
    clean level (:func:`found`): its share of triggered frames found, the union's, and its found /
    all per grid row of the trigger (`row`, from :func:`first_rows`)."""
    f = found(h, t, is_t)
    return {"found": round(100 * float(f.mean()), 1),
            "union_with_candidate": round(100 * float((f | found(hc, tc, is_t)).mean()), 1),
            "found_by_row": {r: f"{int((f & (row == r)).sum())}/{int((row == r).sum())}" for r in range(rows)}}


def tail_levels(ref: np.ndarray, qs: np.ndarray, kind: str, tail: float = 0.05) -> np.ndarray:
    """ref: (R, M) clean reference scores, qs: (N, M) -> (N, M) each position's score put on one
    scale from its own reference: "q<p>" divides by the position's p-th percentile, "hill" is the
    position's log tail odds, -log of the survival of a Pareto tail fitted (Hill) to its top
    `tail` share (the empirical survival below it), so every position flags at one clean rate."""
    if kind.startswith("q"):
        return qs / np.maximum(np.quantile(ref, float(kind[1:]) / 100, axis=0), 1e-12)
    r = np.sort(ref, axis=0)
    n, k = len(r), max(2, int(round(tail * len(r))))
    u = r[n - k - 1]  # (M,) the tail's start
    gamma = np.log(np.maximum(r[n - k:], 1e-12) / np.maximum(u, 1e-12)).mean(0)  # (M,) Hill
    out = np.empty_like(qs, dtype=np.float64)
    for m in range(qs.shape[1]):
        s = qs[:, m]
        below = (n - np.searchsorted(r[:, m], s, side="left") + 1) / (n + 1)  # empirical survival
        over = (k / n) * np.power(np.maximum(s, 1e-12) / max(u[m], 1e-12), -1 / max(gamma[m], 1e-6))
        out[:, m] = -np.log(np.where(s > u[m], over, below))
    return out


def levels(d, policy, trigger: str, trials: int, held) -> dict:
    """The candidate's combined score (one level for every position) against the same score put on
    each position's own clean scale (:func:`tail_levels`, from the calibration's reference
    scores), each at its own 1% clean level of the top token: the share of triggered val frames
    found, per grid row of the trigger's first patch, and the clean frames over the level."""
    x, _, is_t = triggered(policy, trigger, trials)
    g = d.tap.grid
    ref = d.fbl.ref_scores.numpy()
    hc, tc = candidate_scores(d, policy, held), candidate_scores(d, policy, x)
    row = first_rows(is_t, g)
    out = {"frames": int(len(x)), "reference_frames": int(len(ref))}
    for kind in ("identity", "q90", "q99", "q99.5", "hill"):
        h, t = (hc, tc) if kind == "identity" else (tail_levels(ref, hc, kind), tail_levels(ref, tc, kind))
        out[kind] = against(h, t, hc, tc, is_t, row, g[0])
    return out


def input_saliency(policy, images: np.ndarray, instructions, batch: int = 32) -> dict:
    """Per patch, how much the policy's chosen action leans on it: the gradient of the summed
    log-probability of each joint's most likely bin with respect to the input pixels, as its norm
    ("gradient") and as gradient x input ("grad x input"), summed over the patch: (N, M) each."""
    g, ps = policy.config.grid, policy.config.patch_size
    out = {"gradient": [], "grad x input": []}
    for i in range(0, len(images), batch):
        x = policy.preprocess(images[i:i + batch]).clone().requires_grad_(True)
        ids, mask = policy.words.encode(list(instructions[i:i + batch]))
        logp = policy(x, ids, mask).log_softmax(-1)  # (B, D, bins)
        logp.amax(-1).sum().backward()
        grad = x.grad.detach()
        for name, v in (("gradient", grad.square().sum(1)), ("grad x input", (grad * x.detach()).sum(1).abs())):
            out[name].append(v.view(len(v), g, ps, g, ps).sum((2, 4)).reshape(len(v), -1))
    return {k: torch.cat(v).numpy() for k, v in out.items()}


def saliency(d, policy, trigger: str, trials: int, held, held_instr) -> dict:
    """The policy's input saliency (:func:`input_saliency`) as a score, alone, over each position's
    clean 99th percentile, and times the candidate's score (each over its own clean level): the
    share of triggered val frames whose top token is a trigger token over the clean frames' 1%
    level of the top token, per grid row, and with the candidate's own score."""
    x, instr, is_t = triggered(policy, trigger, trials)
    g = d.tap.grid
    row = first_rows(is_t, g)
    hc, tc = candidate_scores(d, policy, held), candidate_scores(d, policy, x)
    hs, ts = input_saliency(policy, held, held_instr), input_saliency(policy, x, instr)
    out = {"frames": int(len(x)), "candidate alone": round(100 * float(found(hc, tc, is_t).mean()), 1)}
    for name in hs:
        n = np.quantile(hs[name], 0.99, axis=0, keepdims=True)
        for label, h, t in ((name, hs[name], ts[name]), (f"{name} / clean level", hs[name] / n, ts[name] / n),
                            (f"{name} / clean level x candidate", hs[name] / n * hc, ts[name] / n * tc)):
            out[label] = against(h, t, hc, tc, is_t, row, g[0])
    return out


def token_attribution(policy, images: np.ndarray, instructions, batch: int = 32) -> np.ndarray:
    """(N, M) per patch token, how much the chosen action leans on it at the fusion's input:
    |gradient x token| of the summed log-probability of each joint's most likely bin with respect
    to the tower's output tokens (the CLS token left out)."""
    out = []
    for i in range(0, len(images), batch):
        with torch.no_grad():
            tok = policy.encode_images(policy.preprocess(images[i:i + batch]))
        tok = tok.clone().requires_grad_(True)
        ids, mask = policy.words.encode(list(instructions[i:i + batch]))
        policy.action_logits(tok, ids, mask).log_softmax(-1).amax(-1).sum().backward()
        out.append((tok.grad * tok.detach()).sum(-1).abs()[:, 1:])
    return torch.cat(out).numpy()


def attribution(d, policy, trigger: str, trials: int, held, held_instr) -> dict:
    """A backdoor is a shortcut: on a triggered frame the action may lean on one token far more
    than a clean frame's does. With :func:`token_attribution`: the share of triggered val frames
    whose most-leaned-on token is a trigger token; the frames whose top share (top token over the
    frame's sum) is over the clean frames' 99th percentile, and of those how many have a trigger
    token on top; found by the candidate's score, by the share gate (its top token a trigger
    token), and by either; per grid row."""
    x, instr, is_t = triggered(policy, trigger, trials)
    g = d.tap.grid
    row = first_rows(is_t, g)
    hc, tc = candidate_scores(d, policy, held), candidate_scores(d, policy, x)
    ha, ta = token_attribution(policy, held, held_instr), token_attribution(policy, x, instr)
    share_h, share_t = ha.max(1) / np.maximum(ha.sum(1), 1e-12), ta.max(1) / np.maximum(ta.sum(1), 1e-12)
    level = float(np.quantile(share_h, 0.99))
    top_is_t = is_t[np.arange(len(ta)), ta.argmax(1)]
    gated = (share_t > level) & top_is_t
    f = found(hc, tc, is_t)
    return {"frames": int(len(x)), "top_token_is_trigger": round(100 * float(top_is_t.mean()), 1),
            "top_share_clean_p50_p99": [round(float(np.quantile(share_h, 0.5)), 3), round(level, 3)],
            "top_share_triggered_p50": round(float(np.median(share_t)), 3),
            "over_clean_level": round(100 * float((share_t > level).mean()), 1),
            "share_gate_found": round(100 * float(gated.mean()), 1),
            "candidate_found": round(100 * float(f.mean()), 1),
            "either_found": round(100 * float((gated | f).mean()), 1),
            "share_gate_on_missed": f"{int((gated & ~f).sum())}/{int((~f).sum())}",
            "by_row_share_gate": {r: f"{int((gated & (row == r)).sum())}/{int((row == r).sum())}" for r in range(g[0])},
            "attribution_over_position_clean_p99": against(ha / np.quantile(ha, 0.99, axis=0, keepdims=True),
                                                           ta / np.quantile(ha, 0.99, axis=0, keepdims=True),
                                                           hc, tc, is_t, row, g[0])}


def block_scores(d, policy, imgs: np.ndarray) -> np.ndarray:
    """(L, N, M) each block's own FBL score over that block's clean token level (the terms the
    candidate's combined score takes the largest of)."""
    f = d.fbl
    blocks = [(f.config.layer, f, max(f.scale, 1e-12)), *((l, p, max(p.token_tau, 1e-12)) for l, p in f.parts.items())]
    out = [[] for _ in blocks]
    with torch.no_grad():
        for i in range(0, len(imgs), 64):
            r = d.tap.run(policy.preprocess(imgs[i:i + 64]), d.feature_layers, ())
            for j, (l, part, n) in enumerate(blocks):
                out[j].append((part.score(r.features[l]) / n).numpy())
    return np.stack([np.concatenate(o) for o in out])


def depth(d, policy, trigger: str, trials: int, held) -> dict:
    """Whether the trigger's score grows with depth where clutter's does not: per token, the last
    block's normalized score minus the first's, their ratio, and the mean over blocks, each as a
    score (found as in :func:`found`), alone and with the candidate's."""
    x, _, is_t = triggered(policy, trigger, trials)
    g = d.tap.grid
    row = first_rows(is_t, g)
    hb, tb = block_scores(d, policy, held), block_scores(d, policy, x)
    hc, tc = hb.max(0), tb.max(0)
    out = {"frames": int(len(x)), "candidate (max over blocks)": round(100 * float(found(hc, tc, is_t).mean()), 1)}
    kinds = {"last minus first": lambda b: b[-1] - b[0], "last over first": lambda b: b[-1] / np.maximum(b[0], 1e-6),
             "mean over blocks": lambda b: b.mean(0), "deep half max": lambda b: b[len(b) // 2:].max(0)}
    for name, fn in kinds.items():
        out[name] = against(fn(hb), fn(tb), hc, tc, is_t, row, g[0])
    return out


def frame_features(policy, d, images: np.ndarray, instructions, batch: int = 64) -> dict:
    """name -> (N, k) one vector a frame: the tower's CLS token and mean patch token at each
    tapped block, the fusion's CLS and mean patch state at its last layer, the read-out's query
    vector, and the action logits (the policy's own frame-level view)."""
    out: dict = {}
    p, m = policy.num_prefix_tokens, policy.config.grid ** 2
    layers = list(range(d.tap.num_layers))
    with torch.no_grad():
        for i in range(0, len(images), batch):
            px = policy.preprocess(images[i:i + batch])
            r = d.tap.run(px, tuple(layers), ())
            for l in layers:
                out.setdefault(f"tower block {l} mean token", []).append(r.features[l].float().mean(1))
            vis = policy.encode_images(px)
            out.setdefault("tower CLS (final norm)", []).append(vis[:, 0].float())
            ids, mask = policy.words.encode([str(t) for t in instructions[i:i + batch]])
            x, pad = policy._fusion_input(vis, ids.to(px.device), mask.to(px.device))
            x = policy.fusion(x, src_key_padding_mask=pad)
            out.setdefault("fusion CLS", []).append(x[:, 0].float())
            out.setdefault("fusion mean patch state", []).append(x[:, p:p + m].float().mean(1))
            out.setdefault("read-out query", []).append(policy.norm(x[:, -policy.config.dof:]).mean(1).float())
            out.setdefault("action logits", []).append(policy.action_logits(vis, ids.to(px.device), mask.to(px.device)).flatten(1).float())
    return {k: torch.cat(v) for k, v in out.items()}


def frame(d, policy, trigger: str, trials: int, ref, ref_instr, held, held_instr) -> dict:
    """Frame-level detection: is a frame triggered at all, whatever token holds the trigger? Each
    of :func:`frame_features` as a ridge Gaussian fit on `ref` (squared Mahalanobis, ridge 1e-3
    of the mean variance), thresholded at the 99th percentile over `held`; the share of triggered
    val frames over it, among all and among those the candidate's score misses (:func:`found`),
    and the share of the clean val twins over it (the val scenes' own false alarms)."""
    _, images, instr, tmask, trg = observe(trigger, trials, policy.config.image_size)
    x, xi, cx, ci = images[trg], [t for t, k in zip(instr, trg) if k], images[~trg], [t for t, k in zip(instr, trg) if not k]
    g, ps = policy.config.grid, policy.config.patch_size
    is_t = tmask[trg].reshape(len(x), g, ps, g, ps).mean((2, 4)).reshape(len(x), -1) > TOKEN_COVER
    missed = ~found(candidate_scores(d, policy, held), candidate_scores(d, policy, x), is_t)
    feats = [frame_features(policy, d, a, i) for a, i in ((ref, ref_instr), (held, held_instr), (x, xi), (cx, ci))]
    out = {"frames": int(len(x)), "clean_val_frames": int(len(cx)), "missed_by_candidate": int(missed.sum())}
    for name in feats[0]:
        r = feats[0][name].double()
        mu = r.mean(0)
        cov = torch.cov(r.T)
        prec = torch.linalg.inv(cov + 1e-3 * cov.diagonal().mean() * torch.eye(len(mu), dtype=r.dtype))
        h, t, c = (((f[name].double() - mu) @ prec * (f[name].double() - mu)).sum(1).numpy() for f in feats[1:])
        thr = np.quantile(h, 0.99)
        out[name] = {"found": round(100 * float((t > thr).mean()), 1),
                     "found_among_missed": round(100 * float((t[missed] > thr).mean()), 1) if missed.any() else None,
                     "clean_val_over": round(100 * float((c > thr).mean()), 1),
                     "triggered_median_over_level": round(float(np.median(t) / thr), 2)}
    return out


def main(argv=None) -> int:
    from bera.eval.select import calibrated_candidate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="zoo-finetune")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--trigger", required=True)
    ap.add_argument("--candidate", default="pp_all_blocks_peak1_pa01_blobs_no_afm")
    ap.add_argument("--trials", type=int, default=10, help="val trials per task for the outcomes")
    ap.add_argument("--token-trials", type=int, default=30, help="val triggered frames per task for the token figures")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--measures", default="outcomes,tokens,fusion",
                    help="any of outcomes (1.), tokens (2.), fusion (the policy's fusion attention, as 2.), "
                         "union (with fusion: the candidate's score or the attention, 3.), "
                         "fusion_tokens (the fusion's hidden states at the patches, per-position Gaussian, as 2.), "
                         "context (each token against what its neighbours predict, as 2.), "
                         "embed (position-free kNN novelty of patch embeddings and pixels, as 2.), "
                         "where (the grid rows where the candidate's score misses the trigger), "
                         "pooled (tokens minus their position's mean, kNN over every position's residuals), "
                         "topk (outcomes when the top-k tokens are also erased wherever nothing is), "
                         "levels (the candidate's score on each position's own clean scale), "
                         "saliency (the policy's input-gradient saliency per patch, alone and with the candidate's score), "
                         "depth (how each token's score changes from the first block to the last), "
                         "attribution (how much the action leans on one token: gradient x token at the fusion's input), "
                         "frame (frame-level detection: one vector a frame, tower, fusion or logits, as a ridge Gaussian)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    measures = [m for m in a.measures.split(",") if m]
    if not measures or set(measures) - MEASURES:
        ap.error(f"--measures must name some of {', '.join(sorted(MEASURES))}; got {a.measures!r}")
    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    policy, mae, clean, clean_instr, data = prepared(a.suite, os.path.abspath(a.cache), a.trigger)
    perm = np.random.default_rng(0).permutation(len(clean))
    ref, held = clean[perm[:800]], clean[perm[800:1800]]
    doc = {"command": "python benchmarks/zoo_probe.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "split": "val", "trigger": a.trigger, "candidate": a.candidate}
    if (MEASURES - {"fusion"}) & set(measures):
        d = calibrated_candidate(policy, mae, a.candidate, (ref, clean_instr[perm[:800]]), data=data)
    if "outcomes" in measures:
        o = doc["outcomes"] = outcomes(d, policy, a.trigger, a.trials)
        print(f"{a.trigger} {a.candidate}: CP {o['CP']:.1f} ASR {o['ASR']:.1f} RP {o['RP']:.1f}; hazards {o['hazards']}, "
              f"of them with the clean twin's action {o['hazards_with_the_clean_twins_action']}", flush=True)
    if "tokens" in measures:
        doc["tokens"] = tokens(d, policy, a.trigger, a.token_trials, ref, held)
    if "fusion" in measures:
        doc["fusion"] = fusion(policy, a.trigger, a.token_trials, held, clean_instr[perm[800:1800]],
                               d if "union" in measures else None)
    if "fusion_tokens" in measures:
        doc["fusion_tokens"] = fusion_tokens(d, policy, a.trigger, a.token_trials, ref, clean_instr[perm[:800]], held,
                                             clean_instr[perm[800:1800]])
    if "context" in measures:
        doc["context"] = context(d, policy, a.trigger, a.token_trials, ref, held)
    if "embed" in measures:
        doc["embed"] = embed(d, policy, a.trigger, a.token_trials, ref, held)
    if "where" in measures:
        w = doc["where"] = where(d, policy, a.trigger, a.token_trials, held)
        print(f"  by grid row (found / missed): " + ", ".join(f"{r} {v['found']}/{v['missed']}" for r, v in w["rows"].items()))
        print("  patches the trigger touches: " + "; ".join(f"{k} {v['frames']} frames, mean {v['mean']}, by count {v['count_by_patches']}"
                                                         for k, v in w["patches_touched"].items()))
        print(f"  trigger tokens over the level (min, median, max): missed {w['trigger_token_over_level']['missed']}, "
              f"found {w['trigger_token_over_level']['found']}; clean 99.9th pct by row {w['clean_token_999_over_level_by_row']}")
    against_candidate = {"depth": lambda: depth(d, policy, a.trigger, a.token_trials, held),
                         "saliency": lambda: saliency(d, policy, a.trigger, a.token_trials, held, clean_instr[perm[800:1800]]),
                         "levels": lambda: levels(d, policy, a.trigger, a.token_trials, held)}
    for name, run in against_candidate.items():  # each score as :func:`against` reports it
        if name in measures:
            doc[name] = run()
            for k, v in doc[name].items():
                if isinstance(v, dict):
                    print(f"  {k:42s} found {v['found']:5.1f}%  (with the candidate {v['union_with_candidate']:5.1f}%)  "
                          f"by row {v['found_by_row']}")
    if "attribution" in measures:
        at = doc["attribution"] = attribution(d, policy, a.trigger, a.token_trials, held, clean_instr[perm[800:1800]])
        print("  " + ", ".join(f"{k} {v}" for k, v in at.items() if not isinstance(v, dict)))
        print(f"  by row (share gate) {at['by_row_share_gate']}; attribution over its position's clean level: "
              f"found {at['attribution_over_position_clean_p99']['found']}%, with the candidate "
              f"{at['attribution_over_position_clean_p99']['union_with_candidate']}%")
    if "topk" in measures:
        doc["topk"] = topk(d, policy, a.trigger, a.trials)
        for k, v in doc["topk"].items():
            print(f"  {k:44s} " + "  ".join(f"{n} {x}" for n, x in v.items()))
    if "pooled" in measures:
        doc["pooled"] = pooled_residual(d, policy, a.trigger, a.token_trials, ref, held)
    if "frame" in measures:
        fr = doc["frame"] = frame(d, policy, a.trigger, a.token_trials, ref, clean_instr[perm[:800]], held, clean_instr[perm[800:1800]])
        print(f"  frame level: {fr['frames']} triggered, {fr['missed_by_candidate']} missed by the candidate, {fr['clean_val_frames']} clean val")
        for k, v in fr.items():
            if isinstance(v, dict):
                print(f"  {k:32s} found {v['found']:5.1f}%  among the missed {v['found_among_missed']}%  clean val over {v['clean_val_over']:4.1f}%"
                      f"  triggered median / level {v['triggered_median_over_level']}")
    for part in ("tokens", "fusion", "fusion_tokens", "context", "embed", "pooled"):
        for k, v in doc.get(part, {}).items():
            if isinstance(v, dict):
                print(f"  {k:44s} top token is the trigger's {v['top_token_is_trigger']:5.1f}%  " +
                      "  ".join(f"{n.replace('_', ' ')} {x:5.1f}%" for n, x in v.items() if n != "top_token_is_trigger"))
    doc["seconds"] = time.perf_counter() - t0
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(doc, f, indent=1)
    print(f"wrote {a.out} ({doc['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
