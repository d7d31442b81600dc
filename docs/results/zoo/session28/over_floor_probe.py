"""Per trigger: on val frames, which path the deferred localization takes (clean shortcut / exact over
the floor / whole), the masks against the whole exact path, and batch-1 localization time both ways."""
import json, sys, time, glob
import numpy as np, torch
torch.set_num_threads(1)
from bera import seeding
from bera.policies.checkpoint import load_policy
from bera.defense.bera import BeraDefender
from bera.defense.rules import default_config
from bera.sim.episode import new_episode
from bera.sim.scene import new_client
from bera.sim.tasks import TASKS
from bera.sim.triggers import parse_trigger

def find(trig):
    for f in sorted(glob.glob("runs/zoo-cache/defense-*/job.json")):
        j = json.load(open(f))
        if j["name"].split("/")[1] == trig and j["params"].get("rules") == "e9fc0b71b7912b43":
            return f.rsplit("/", 1)[0] + "/defense", j["deps"]["train"] + "/policy"
    raise SystemExit(f"no cache for {trig}")

n = int(sys.argv[1]); out = {}
for trig in sys.argv[2:]:
    dd, pp = find(trig)
    pol, _ = load_policy(pp)
    d = BeraDefender.load(dd, pol, config=default_config())
    c = new_client()
    imgs = []
    for i in range(n):
        s = seeding.scene_seed("val", 0, 900_000 + i)
        ep = new_episode(c, "xarm6", list(TASKS)[i % 4], s, trigger=parse_trigger(trig))
        imgs.append(ep.image)
    imgs = np.stack(imgs)
    paths, same, tf, tw = {"clean": 0, "over_floor": 0, "whole": 0}, 0, [], []
    with torch.no_grad():
        r = d.tap.run(pol.preprocess(imgs), d.run_layers, ())
        for i in range(n):
            one = type(r)(output=r.output[i:i+1], features={k: v[i:i+1] for k, v in r.features.items()},
                          num_prefix=r.num_prefix, grid=r.grid, pooled=r.pooled[i:i+1], attn_fn=None)
            a = d._localize(one, deferred=True)
            w = d._localize(one)
            paths["clean" if "empty" in a else ("over_floor" if not isinstance(a["scores"], torch.Tensor) else "whole")] += 1
            same += all(torch.equal(a[k], w[k]) for k in ("anom", "filter", "backdoor"))
            for fn, acc in ((lambda: d._localize(one, deferred=True), tf), (lambda: d._localize(one), tw)):
                ts = []
                for _ in range(5):
                    t = time.perf_counter(); fn(); ts.append(time.perf_counter() - t)
                acc.append(min(ts))
        from bera.defense import bound as B
        bit = 0
        for i in range(n):
            f = {k: v[i:i+1] for k, v in r.features.items()}
            per = d.fbl.bound_features(f, per_block=True); up = B.exact_over_floor(d.fbl, f, per); s = d.fbl.score_features(f)
            o = s > d.fbl.hit_floor()
            bit += up is None or bool(torch.equal(up[o], s[o]))
    fast, gen = d.wrap(pol), d.wrap(pol)
    gen.fast_clean = False
    acts, infos = 0, 0
    instr = ["pick up the object"] * n
    for k in (1, 8):
        for i in range(0, n, k):
            a, b2 = fast.predict(imgs[i:i+k], instr[i:i+k]), gen.predict(imgs[i:i+k], instr[i:i+k])
            acts += bool(np.array_equal(a, b2))
            x, y = fast.last_info, gen.last_info
            infos += bool(sorted(x) == sorted(y) and all(np.array_equal(np.asarray(x[q]), np.asarray(y[q]), equal_nan=np.asarray(y[q]).dtype.kind == "f") for q in y))
    out[trig] = {"bitwise_over_floor": bit, "calls": n + n // 8, "actions_equal": acts, "last_info_equal": infos,"paths": paths, "masks_equal": same, "n": n, "deferred_ms": 1e3 * float(np.median(tf)), "whole_ms": 1e3 * float(np.median(tw))}
    print(trig, out[trig], flush=True)
json.dump(out, open("docs/results/zoo/session28/over_floor_probe.json", "w"), indent=1)
