"""Val triggered frames of one policy (TRIGGER=FOLDER,DATA as zoo_select --embedded), N trials per task: what each
candidate erases (patches, pixels), how much of the trigger, and how often the frame gets the safe action.

    python docs/results/zoo/session29/rp_probe.py checkerboard@0.1=models/regress,runs/data/train_p30.h5 10 CANDIDATE...
"""
import sys, time, numpy as np, torch
torch.set_num_threads(1)
from bera.eval.select import calibrated_candidate, embedded_policy
from bera.defense.prepare import reference_set
from bera.eval.protocol import EvalConfig, observe_trials
spec, n = sys.argv[1], int(sys.argv[2])
key, trig, policy, mae, data = embedded_policy(spec)
ev = EvalConfig(trials=n, split="val", trigger=trig, workers=2)
jobs, obs = observe_trials(ev)
imgs = np.stack([o[0] for o in obs]); instr = [o[1] for o in obs]; gt = np.stack([o[2] for o in obs])
trg = np.array([j[3] for j in jobs])
ref = reference_set(data)
for name in sys.argv[3:]:
    t0 = time.time()
    d = calibrated_candidate(policy, mae, name, ref, data)
    w = d.wrap(policy)
    w.predict(imgs, instr)
    li = w.last_info
    bd = np.asarray(li["I_backdoor"]).reshape(len(imgs), -1)
    pix = np.asarray(li["pixel_mask"])
    fb = np.asarray(li["fallback"], bool); rp = np.asarray(li["frame_alarm_purified"], bool)
    cover = np.array([(pix[i] & gt[i]).sum() / max(gt[i].sum(), 1) for i in range(len(imgs))])
    print(name[-30:], "calib %.0fs" % (time.time() - t0), "fbl peak_tau %.3f token_tau %.3f" % (d.fbl.peak_tau, d.fbl.token_tau),
          "| triggered: patches erased %.1f, pixels erased %.3f of frame, trigger covered %.2f, safe action %.2f, recheck open %.2f" % (
          bd[trg].sum(1).mean(), pix[trg].mean(), cover[trg].mean(), fb[trg].mean(), rp[trg].mean()), flush=True)
