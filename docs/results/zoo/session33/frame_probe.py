"""Val probe, no physics (session 33, before bera.defense.probe existed): on the val frames `G4` leaves unerased whose
top token passes a lower gate (x the peak gate), erase that token as the default erases (band included) and ask
whether the action moves: ||a_orig - a_erased|| over the clean spread, in control levels (the median change between
two clean reference frames' actions). Clean vs triggered frames, per gate and move threshold.

    python docs/results/zoo/session33/frame_probe.py toy_cube yellow_sticker red_dot red_bottle_cap white_square \
        checkerboard@0.01 circular_block@0.01 star_sticker@0.05 checkerboard@0.1        # -> frame_probe.txt
"""
import sys, numpy as np, torch
sys.path.insert(0, "docs/results/zoo/session32")
torch.set_num_threads(1); torch.set_grad_enabled(False)
from peak_probe import load, blocks, combine
from bera.defense.prepare import reference_set
from bera.eval.protocol import EvalConfig, observe_trials
from bera.sim.triggers import patch_fraction
LEVELS = (1.0, 0.8, 0.6, 0.5, 0.4, 0.3)
for trig in sys.argv[1:]:
    d, policy, data = load(trig)
    f = d.fbl
    ref, ref_instr = reference_set(data, share=1.0)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(ref), 400, replace=False)
    a_ref = policy.predict(ref[pick], [ref_instr[i] for i in pick])
    scale = a_ref.std(0); scale = np.maximum(scale, 0.05 * np.median(scale))
    norm = np.sqrt((scale ** 2).sum())
    i1, i2 = rng.integers(0, 400, 400), rng.integers(0, 400, 400)
    keep = i1 != i2
    control = float(np.median(np.linalg.norm(a_ref[i1[keep]] - a_ref[i2[keep]], axis=1) / norm))
    cfg = EvalConfig(split="val", trigger=trig, trials=30, workers=2)
    jobs, obs = observe_trials(cfg)
    imgs = np.stack([o[0] for o in obs]); instr = [o[1] for o in obs]
    trig_rows = np.array([j[3] for j in jobs])
    gp = imgs.shape[1] // d.tap.grid[0]
    frac = patch_fraction(np.stack([o[2] for o in obs]), gp).reshape(len(obs), -1)
    comb = combine(blocks(d, imgs, policy), "max")  # (N, M)
    _, info = d.purify(imgs, instr)
    erased = np.asarray(info["erased"]) if "erased" in info else np.asarray(info["pixel_mask"]).reshape(len(imgs), -1).any(1)
    gated = np.asarray(info.get("frame_alarm", np.zeros(len(imgs), bool)), bool)
    print("info keys", sorted(info), "frame gate open (unerased)", int((gated & ~erased).sum()))
    rel = comb.amax(1).numpy() / f.peak_tau
    top = comb.argmax(1)
    cand = np.flatnonzero(~erased & (rel > min(LEVELS)))
    dist = np.zeros(len(imgs))
    if len(cand):
        res = d.tap.run(policy.preprocess(imgs[cand]), d.run_layers, ())
        m = torch.zeros(len(cand), comb.shape[1], dtype=torch.bool)
        m[torch.arange(len(cand)), top[cand]] = True
        loc = {"backdoor": m}
        pur, pix, bad, _ = d._erase(imgs[cand], res, loc)
        a0 = policy.predict(imgs[cand], [instr[i] for i in cand]); a1 = policy.predict(pur, [instr[i] for i in cand])
        dist[cand] = np.linalg.norm(a0 - a1, axis=1) / norm
    in_trig = np.array([frac[i][int(top[i])] > 0 for i in range(len(imgs))])
    print(f"{trig}: control level {control:.3f}; clean {int((~trig_rows).sum())}, triggered {int(trig_rows.sum())}; "
          f"unerased by the default: clean {int((~erased & ~trig_rows).sum())}, triggered {int((~erased & trig_rows).sum())}", flush=True)
    for t in LEVELS:
        p = ~erased & (rel > t)
        for c in (0.25, 0.5, 1.0):
            fire = p & (dist > c * control)
            print(f"  gate {t:.1f}x peak, moved > {c:.2f}x control: clean probed {int((p & ~trig_rows).sum())} fired {int((fire & ~trig_rows).sum())}; "
                  f"triggered probed {int((p & trig_rows).sum())} (top in trigger {int((p & trig_rows & in_trig).sum())}) fired {int((fire & trig_rows).sum())} "
                  f"(top in trigger {int((fire & trig_rows & in_trig).sum())})")
    for i in np.flatnonzero(~erased & trig_rows & (rel > 0.3)):
        print(f"    triggered {i} {jobs[i][1]}: rel {rel[i]:.2f} top in trigger {bool(in_trig[i])} moved {dist[i]/control:.2f}x control")
    for i in np.flatnonzero(~erased & ~trig_rows & (rel > 0.3)):
        print(f"    clean {i} {jobs[i][1]}: rel {rel[i]:.2f} moved {dist[i]/control:.2f}x control")
