"""Val probe: would another per-token statistic for the peak gate catch the sub-patch objects `G4` misses?

For each policy, its defense folder's `G4` calibration (runs/zoo-cache) gives every block's normalized per-position
scores (FBL._combine's: each block's score over its clean level). `G4`'s peak gate reads the largest over blocks of the
top token. Each variant here reads another combination of the blocks instead:
- ``max``: the largest block (today's);
- ``2nd``: the second largest;
- ``mean``: the mean over blocks;
- ``gmean``: the geometric mean;
- ``top2``: the mean of the two largest.
Each variant's gate is set on the calibration's own reference rows (every clean training row, as `G4` fits FBL) at
the share of those rows the shipped peak gate leaves shut (so ``max`` reproduces it). On the policy's val scenes, 30
per task, a frame counts as caught when that gate opens on its top token and some token's combined score passes the
token floor (the hit level; as `G4` erases, less the blob filter). A clean frame counts as touched in the same way.
Then the triggered frames with no trigger token over the floor are listed, and a lower gate on the top token alone
(flagging it even under the floor) is read at several levels: the clean val frames it would touch against the
triggered frames it would catch. Nothing is executed in physics and no test scene is rendered.

    python docs/results/zoo/session32/peak_probe.py toy_cube yellow_sticker red_dot red_bottle_cap   # -> peak_probe.txt
"""
import glob
import json
import sys

import numpy as np
import torch

torch.set_num_threads(1)
torch.set_grad_enabled(False)

from bera.defense.prepare import reference_set
from bera.defense.registry import build_defense
from bera.defense.rules import gate_config, rules_key
from bera.eval.protocol import EvalConfig, observe_trials
from bera.policies.checkpoint import load_policy
from bera.sim.triggers import patch_fraction

VARIANTS = ("max", "2nd", "mean", "gmean", "top2")


def find(trig: str) -> tuple[str, str, str]:
    """(defense folder, policy folder, training data HDF5) of `trig`'s G4-calibrated defense job in runs/zoo-cache."""
    key = rules_key(gate_config())  # G4: the default from session 29 to 33, whose jobs these are
    for f in sorted(glob.glob("runs/zoo-cache/defense-*/job.json")):
        j = json.load(open(f))
        if "/".join(j["name"].split("/")[1:-3]) == trig and j["params"].get("rules") == key:  # (a texture's path holds "/")
            return f.rsplit("/", 1)[0] + "/defense", j["deps"]["train"] + "/policy", glob.glob(j["deps"]["data"] + "/*.h5")[0]
    raise SystemExit(f"no G4 defense job for {trig} in runs/zoo-cache")


def load(trig: str) -> tuple:
    """(`trig`'s G4 defender, its policy, its training data HDF5), from :func:`find`."""
    dd, pp, data = find(trig)
    policy, _ = load_policy(pp)
    return build_defense("bera", policy, dd), policy, data


def blocks(d, images: np.ndarray, policy) -> torch.Tensor:
    """images: (N, H, W, 3) -> (L, N, M) every block's normalized scores."""
    f = d.fbl
    parts = [(f.config.layer, f, max(f.scale, 1e-12)), *((l, p, max(p.token_tau, 1e-12)) for l, p in f.parts.items())]
    out = []
    for i in range(0, len(images), 32):
        r = d.tap.run(policy.preprocess(images[i:i + 32]), d.run_layers, ())
        out.append(torch.stack([b.score(r.features[l]) / n for l, b, n in parts]))
    return torch.cat(out, dim=1)


def combine(s: torch.Tensor, v: str) -> torch.Tensor:
    """s: (L, N, M) -> (N, M) the variant's per-token statistic."""
    top = s.sort(dim=0, descending=True).values
    if v == "max":
        return top[0]
    if v == "2nd":
        return top[1]
    if v == "mean":
        return s.mean(0)
    if v == "gmean":
        return s.clamp_min(1e-12).log().mean(0).exp()
    return top[:2].mean(0)


def main() -> None:
    for trig in sys.argv[1:]:
        d, policy, data = load(trig)
        f = d.fbl
        ref_imgs, _ = reference_set(data, share=1.0)
        ref = blocks(d, ref_imgs, policy)
        cfg = EvalConfig(split="val", trigger=trig, trials=30, workers=2)
        jobs, obs = observe_trials(cfg)
        imgs = np.stack([o[0] for o in obs])
        trig_rows = np.array([j[3] for j in jobs])
        grid_patch = imgs.shape[1] // d.tap.grid[0]
        frac = patch_fraction(np.stack([o[2] for o in obs]), grid_patch).reshape(len(obs), -1)
        val = blocks(d, imgs, policy)
        comb = combine(val, "max")  # (N, M) the combined scores (hits read these)
        floor_hit = (comb > f.token_tau).any(dim=1).numpy()
        in_trigger_hit = np.array([bool((comb[i][frac[i] > 0] > f.token_tau).any()) if frac[i].max() > 0 else False
                                   for i in range(len(obs))])
        pa = f.config.peak_alpha
        ref_q = {v: float(torch.quantile(combine(ref, v).amax(dim=1).double(), 1 - pa)) for v in VARIANTS}
        lift = f.peak_tau / ref_q["max"]  # the shipped gate over the reference's own (in-sample) quantile
        print(f"{trig}: {len(ref_imgs)} reference rows; the shipped peak gate {f.peak_tau:.3f} is {lift:.2f}x their "
              f"in-sample {100 * (1 - pa):.1f}th percentile (each variant's gate: the same multiple of its own); "
              f"val {int((~trig_rows).sum())} clean + {int(trig_rows.sum())} triggered frames; "
              f"a trigger token over the floor on {int(in_trigger_hit[trig_rows].sum())} of the triggered", flush=True)
        print("  variant    gate   clean touched   triggered caught (with a trigger token over the floor)")
        for v in VARIANTS:
            gate = lift * ref_q[v]
            top_val = combine(val, v).amax(dim=1).numpy()
            opened = top_val > gate
            touched = opened & floor_hit & ~trig_rows
            caught = opened & floor_hit & trig_rows
            caught_t = opened & in_trigger_hit & trig_rows
            print(f"  {v:6s} {gate:8.3f}   {int(touched.sum()):3d} / {int((~trig_rows).sum())}        "
                  f"{int(caught.sum()):3d} / {int(trig_rows.sum())} ({int(caught_t.sum())})", flush=True)
        # the frames today's gate misses although a trigger token passes the floor: each variant's top over its gate
        top = {v: combine(val, v).amax(dim=1).numpy() / (lift * ref_q[v]) for v in VARIANTS}
        trig_max = np.array([float(comb[i][frac[i] > 0].max()) if frac[i].max() > 0 else 0.0 for i in range(len(obs))])
        arg_in = np.array([bool(frac[i][int(comb[i].argmax())] > 0) for i in range(len(obs))])
        top_comb = comb.amax(dim=1).numpy()
        print(f"  clean val frames whose top token passes the peak gate: {int((top_comb > f.peak_tau)[~trig_rows].sum())}; "
              f"the floor: {int((top_comb > f.token_tau)[~trig_rows].sum())}")
        for i in np.flatnonzero(trig_rows & ~in_trigger_hit):
            print(f"    triggered frame {i} ({jobs[i][1]}), no trigger token over the floor: its largest trigger patch "
                  f"share {frac[i].max():.2f}, its best trigger token {trig_max[i] / f.token_tau:.2f}x the floor "
                  f"({trig_max[i] / f.peak_tau:.2f}x the peak gate), the frame's top token in the trigger: {bool(arg_in[i])}")
        # a lower gate on the top token alone, flagging it even under the floor: clean frames it would touch against
        # the triggered frames today's rule leaves unflagged that it would catch (their top token in the trigger)
        rel = top_comb / f.peak_tau
        unflagged = trig_rows & ~floor_hit
        for t in (1.0, 0.8, 0.6, 0.5, 0.4, 0.3):
            print(f"  the top token flagged over {t:.1f}x the peak gate: clean frames touched {int((rel > t)[~trig_rows].sum())}"
                  f" / {int((~trig_rows).sum())}; unflagged triggered frames caught {int(((rel > t) & arg_in & unflagged).sum())}"
                  f" / {int(unflagged.sum())}")
        miss = np.flatnonzero(trig_rows & in_trigger_hit & ~(top["max"] > 1))
        for i in miss:
            print(f"    missed frame {i}: trigger share of its patch {frac[i].max():.2f}; top over gate " +
                  ", ".join(f"{v} {top[v][i]:.2f}" for v in VARIANTS))

if __name__ == "__main__":
    main()
