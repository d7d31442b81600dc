"""Val, no physics: which erasure should the counterfactual probe ask about? On the val frames `G4` leaves unerased
whose top token passes 0.3x the peak gate, each candidate mask is erased as the default erases (band included) and
the action change read in control levels (bera.defense.probe.Probe, fitted on the policy's clean reference rows):
- top1: the top token (the probe's mask today);
- pair: the top token and its highest-scoring 8-neighbour (a sub-patch object on a patch border);
- quad: the 2x2 block holding the top token with the largest score sum;
- nine: the 3x3 block around the top token.
Each frame: the top token's score over the peak gate, whether it lies in the trigger, and each mask's move.
Folders as probe_eval.py's (the G4 calibration beside the d64e1d1 reconstructor). No test scene is rendered.

    python docs/results/zoo/session34/probe_masks.py yellow_sticker toy_cube red_dot red_bottle_cap two_tone_soft@0.05
"""
import os, sys, numpy as np, torch
sys.path.insert(0, "docs/results/zoo/session32")
torch.set_num_threads(1); torch.set_grad_enabled(False)
from peak_probe import find, blocks, combine
from bera.defense.alarm import change_score
from bera.defense.prepare import reference_set
from bera.defense.probe import fit_probe
from bera.defense.registry import build_defense
from bera.eval.protocol import EvalConfig, observe_trials
from bera.policies.checkpoint import load_policy
from bera.sim.triggers import patch_fraction


def masks(score: torch.Tensor, g: int) -> dict:
    """score: (M,) one frame's combined scores on a g x g grid -> name -> (M,) bool, 1 = erase."""
    s = score.view(g, g)
    top = int(score.argmax()); r, c = divmod(top, g)
    out = {}
    m = torch.zeros(g, g, dtype=torch.bool); m[r, c] = True; out["top1"] = m.clone()
    nb = [(r + i, c + j) for i in (-1, 0, 1) for j in (-1, 0, 1) if (i or j) and 0 <= r + i < g and 0 <= c + j < g]
    rr, cc = max(nb, key=lambda p: float(s[p]))
    m2 = m.clone(); m2[rr, cc] = True; out["pair"] = m2
    quads = [(r0, c0) for r0 in (r - 1, r) for c0 in (c - 1, c) if 0 <= r0 and r0 + 1 < g and 0 <= c0 and c0 + 1 < g]
    r0, c0 = max(quads, key=lambda p: float(s[p[0]:p[0] + 2, p[1]:p[1] + 2].sum()))
    m4 = torch.zeros(g, g, dtype=torch.bool); m4[r0:r0 + 2, c0:c0 + 2] = True; out["quad"] = m4
    m9 = torch.zeros(g, g, dtype=torch.bool); m9[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = True; out["nine"] = m9
    return {k: v.flatten() for k, v in out.items()}


for trig in sys.argv[1:]:
    dd, pp, data = find(trig)
    rec = f"runs/recsize/zoo_{trig}/d64e1d1"
    dd = rec if os.path.isdir(rec) else dd
    policy, _ = load_policy(pp)
    d = build_defense("bera", policy, dd)
    ref, instr_ref = reference_set(data, share=1.0)
    pr = fit_probe(policy, ref, instr_ref)
    jobs, obs = observe_trials(EvalConfig(split="val", trigger=trig, trials=30, workers=2))
    imgs = np.stack([o[0] for o in obs]); instr = [o[1] for o in obs]
    trig_rows = np.array([j[3] for j in jobs])
    g = d.tap.grid[0]
    frac = patch_fraction(np.stack([o[2] for o in obs]), imgs.shape[1] // g).reshape(len(obs), -1)
    comb = combine(blocks(d, imgs, policy), "max")  # (N, M)
    _, info = d.purify(imgs, instr)
    erased = np.asarray(info["erased"])
    rel = comb.amax(1).numpy() / d.fbl.peak_tau
    cand = np.flatnonzero(~erased & (rel > 0.3))
    a0 = policy.predict(imgs[cand], [instr[i] for i in cand])
    res = d.tap.run(policy.preprocess(imgs[cand]), d.run_layers, ())
    moves = {}
    for name in ("top1", "pair", "quad", "nine"):
        m = torch.stack([masks(comb[i], g)[name] for i in cand])
        pur, _, _, _ = d._erase(imgs[cand], res, {"backdoor": m})
        a1 = policy.predict(pur, [instr[i] for i in cand])
        moves[name] = change_score(a0, a1, pr.scale) / pr.control
    print(f"{trig}: unerased with top over 0.3x the peak gate: clean {int((~trig_rows[cand]).sum())}, triggered {int(trig_rows[cand].sum())}")
    for j, i in enumerate(cand):
        top = int(comb[i].argmax())
        kind = "triggered" if trig_rows[i] else "clean    "
        print(f"  {kind} {i:3d} {jobs[i][1]:14s} rel {rel[i]:.2f} top in trigger {frac[i][top] > 0!s:5s} "
              + " ".join(f"{k} {v[j]:.2f}" for k, v in moves.items()), flush=True)
