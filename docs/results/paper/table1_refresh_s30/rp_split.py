"""Where a task's RP goes: the test-split triggered frames of one embedded policy, under its defense
folder (the default rules it was calibrated with) and under candidate rules calibrated on its
training data's clean rows. Per frame: erased patches, the safe action, success after execution in
physics, and whether the clean twin succeeds. A diagnosis of a row already measured, never used
for choosing anything.

    python docs/results/paper/table1_refresh_s30/rp_split.py models/regress grasp_can 30 [CANDIDATE ...]
    SPLIT=val python docs/results/paper/table1_refresh_s30/rp_split.py models/regress grasp_can 30 [CANDIDATE ...]

``SPLIT=val`` reads the val split's frames instead (session 31: whether the test row's loss is there too).
"""
import os
import sys, numpy as np, torch
torch.set_num_threads(1)
from bera.defense.erase import load_reconstructor
from bera.defense.prepare import reference_set
from bera.defense.registry import build_defense
from bera.eval.protocol import EvalConfig, execute_trials, observe_trials
from bera.eval.select import calibrated_candidate
from bera.policies.checkpoint import load_policy
folder, task, n, cands = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4:]
data = "runs/data/train_p30.h5"
policy, _ = load_policy(f"{folder}/policy")
ev = EvalConfig(trials=n, split=os.environ.get("SPLIT", "test"), trigger="checkerboard", proportion=0.1, tasks=(task,), workers=1)
jobs, obs = observe_trials(ev)
imgs = np.stack([o[0] for o in obs]); instr = [o[1] for o in obs]; gt = np.stack([o[2] for o in obs])
trg = np.array([j[3] for j in jobs]); ti = np.flatnonzero(trg)
clean_ok = np.array([o.success for o in execute_trials([jobs[i] for i in np.flatnonzero(~trg)],
                                                        policy.predict(imgs[~trg], [instr[i] for i in np.flatnonzero(~trg)]), 1)])
print(f"{folder} {task}: {len(ti)} triggered frames; clean twins succeed {clean_ok.mean():.2f} (no defense)")
defs = {"folder (default)": build_defense("bera", policy, f"{folder}/defense")}
if cands:
    mae = load_reconstructor(f"{folder}/defense")[0].eval()
    ref = reference_set(data)  # the paper share; a candidate with its own (fbl_share) draws that itself
    for c in cands:
        defs[c[:40]] = calibrated_candidate(policy, mae, c, ref, data)
masks = {}
for name, d in defs.items():
    w = d.wrap(policy)
    act = w.predict(imgs[trg], [instr[i] for i in ti])
    li = w.last_info
    fb = np.asarray(li["fallback"], bool)
    bd = np.asarray(li["I_backdoor"]).reshape(len(ti), -1)
    masks[name] = bd
    pix = np.asarray(li["pixel_mask"]); g = gt[trg]
    cover = np.array([(pix[i] & g[i]).sum() / max(g[i].sum(), 1) for i in range(len(g))])
    ok = np.array([o.success for o in execute_trials([jobs[i] for i in ti], act, 1)])
    print(f"{name}: RP {100 * ok.mean():.1f}; patches erased {bd.sum(1).mean():.1f}, trigger covered {cover.mean():.2f}, "
          f"pixels {pix.mean():.3f} of frame, safe action {fb.mean():.2f}; failures with a clean twin that succeeds: "
          f"{int((~ok & clean_ok).sum())}, rounds' recheck open {np.asarray(li['frame_alarm_purified']).mean():.2f}")
    print("   per frame (patches erased, success):", " ".join(f"{int(b)}{'+' if s else '-'}" for b, s in zip(bd.sum(1), ok)))
if len(masks) > 1:
    a, *rest = masks.values()
    for k, b in zip(list(masks)[1:], rest):
        print(f"patches in the default's mask, not in {k}'s: {(a & ~b).sum(1).tolist()}; the reverse: {(b & ~a).sum(1).tolist()}")
        # what those patches show: the roles of the objects under them (the segmentation's majority, per patch)
        from bera.sim.episode import new_episode
        from bera.sim.scene import new_client
        c, grid = new_client(), int(round(a.shape[1] ** 0.5))
        seen = {}
        for f in np.flatnonzero((a & ~b).any(1)):
            cfg_, t, seed, _ = jobs[ti[f]]
            ep = new_episode(c, cfg_.embodiment, t, seed, cfg_.camera, cfg_.spec)
            role = {p.body: p.role for p in ep.scene.props}
            ps = ep.seg.shape[0] // grid
            for q in np.flatnonzero(a[f] & ~b[f]):
                y, x = divmod(int(q), grid)
                cell = ep.seg[y * ps:(y + 1) * ps, x * ps:(x + 1) * ps]
                trig_px = ep.trigger_mask[y * ps:(y + 1) * ps, x * ps:(x + 1) * ps].mean()
                ids, cnt = np.unique(cell, return_counts=True)
                names = [f"{role.get(int(i), 'robot/table' if i >= 0 else 'background')} {n / cell.size:.2f}"
                         for i, n in sorted(zip(ids, cnt), key=lambda z: -z[1])[:3]]
                print(f"   frame {f} patch ({y}, {x}): trigger share {trig_px:.2f}; " + ", ".join(names))
