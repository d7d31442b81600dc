import json, sys, glob
import numpy as np, torch
torch.set_num_threads(1)
sys.argv = ["x", "24", "red_dot"]
exec(open("docs/results/zoo/session28/over_floor_probe.py").read().split("n = int(sys.argv[1])")[0])
from bera.defense import bound as B
dd, pp = find("red_dot")
pol, _ = load_policy(pp)
d = BeraDefender.load(dd, pol, config=default_config())
c = new_client()
imgs = np.stack([new_episode(c, "xarm6", list(TASKS)[i % 4], seeding.scene_seed("val", 0, 900_000 + i), trigger=parse_trigger("red_dot")).image for i in range(24)])
f0 = d.fbl
print("frame_tau", f0.frame_tau, "token_tau", f0.token_tau, "ratio", f0.config.ratio)
with torch.no_grad():
    r = d.tap.run(pol.preprocess(imgs), d.run_layers, ())
    for i in range(24):
        f = {k: v[i:i+1] for k, v in r.features.items()}
        per = f0.bound_features(f, per_block=True); u = per.amax(0); s = f0.score_features(f)
        share = float((per > f0.token_tau).any(1).float().mean())
        print(i, "bound med %.4f exact med %.4f  share %.2f shut %s" % (u.median(), s.median(), share, bool(f0.median_shut(u))))
