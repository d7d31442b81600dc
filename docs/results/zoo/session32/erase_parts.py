"""The triggered frame's erase step at batch 1 on the embedded default, piece by piece: speed.py's 16 triggered test
frames, 300 calls each, medians in ms.

    python docs/results/zoo/session32/erase_parts.py     # -> erase_parts.txt
"""
import sys, time, numpy as np, torch
sys.path.insert(0, "benchmarks")
torch.set_num_threads(1); torch.set_grad_enabled(False)
from speed import frames
from bera.defense.registry import build_defense
from bera.defense.erase import to_pixels, paste
from bera.defense.masks import dilate_mask, patch_to_pixel, dilate_pixels
from bera.policies.checkpoint import load_policy
policy, _ = load_policy("models/default/policy")
D = build_defense("bera", policy, "models/default/defense")
clean, trig, instr, _ = frames(16)
rs = [D.tap.run(policy.preprocess(trig[i:i+1]), D.run_layers, D.afm.layers) for i in range(16)]
locs = [D.localize(r, None, deferred=True) for r in rs]
R = D.reconstructor
def t(fn, n=300):
    ts=[]
    for i in range(n):
        j = i % 16; a=time.perf_counter(); fn(j); ts.append(time.perf_counter()-a)
    return np.median(ts)*1e3
c = D.config
print("erase total %.3f" % t(lambda j: D._erase(trig[j:j+1], rs[j], locs[j])))
mask = [dilate_mask(l["backdoor"], D.tap.grid, c.dilate) for l in locs]
print("dilate_mask %.3f" % t(lambda j: dilate_mask(locs[j]["backdoor"], D.tap.grid, c.dilate)))
pix = [patch_to_pixel(m, D.tap.grid, D.tap.patch_size) for m in mask]
print("patch_to_pixel %.3f" % t(lambda j: patch_to_pixel(mask[j], D.tap.grid, D.tap.patch_size)))
print("dilate_pixels %.3f" % t(lambda j: dilate_pixels(pix[j], c.band)))
m2 = [dilate_mask(m, D.tap.grid, 1) for m in mask]
px = [to_pixels(trig[j:j+1], "cpu") for j in range(16)]
print("to_pixels %.3f" % t(lambda j: to_pixels(trig[j:j+1], "cpu")))
print("predict_image %.3f" % t(lambda j: R.predict_image(px[j], rs[j].pooled, m2[j])))
print("encoder %.3f" % t(lambda j: R.forward_encoder(px[j], m2[j])))
g = [R.forward_encoder(px[j], m2[j]) for j in range(16)]
print("decoder %.3f" % t(lambda j: R.forward_decoder(rs[j].pooled, g[j])))
print("one block %.3f" % t(lambda j: R.encoder[0](g[j])))
print("patchify %.3f" % t(lambda j: R.patchify(px[j])))
rec = [R.predict_image(px[j], rs[j].pooled, m2[j]) for j in range(16)]
pp = [dilate_pixels(p, c.band) for p in pix]
print("paste %.3f" % t(lambda j: paste(trig[j:j+1], rec[j], pp[j])))
print("masked share", np.mean([m.float().mean().item() for m in m2]))
