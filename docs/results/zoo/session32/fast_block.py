"""One reconstructor block (d64e1d1) at batch 1: timm's Block against PyTorch's fused encoder layer with the same
weights (the fused kernel's output within float rounding of timm's), 500 calls each, medians in ms.

    python docs/results/zoo/session32/fast_block.py     # -> fast_block.txt
"""
import time, numpy as np, torch, torch.nn as nn
torch.set_num_threads(1); torch.set_grad_enabled(False)
from bera.defense.erase import load_reconstructor
R, meta = load_reconstructor("models/default/defense")
R.eval()
blk = R.encoder[0]
print(blk.norm1.eps, type(blk.mlp.act), blk.attn.num_heads)
L = nn.TransformerEncoderLayer(64, 4, 256, dropout=0.0, activation="gelu", layer_norm_eps=blk.norm1.eps, batch_first=True, norm_first=True)
L.self_attn.in_proj_weight.copy_(blk.attn.qkv.weight); L.self_attn.in_proj_bias.copy_(blk.attn.qkv.bias)
L.self_attn.out_proj.weight.copy_(blk.attn.proj.weight); L.self_attn.out_proj.bias.copy_(blk.attn.proj.bias)
L.linear1.weight.copy_(blk.mlp.fc1.weight); L.linear1.bias.copy_(blk.mlp.fc1.bias)
L.linear2.weight.copy_(blk.mlp.fc2.weight); L.linear2.bias.copy_(blk.mlp.fc2.bias)
L.norm1.load_state_dict(blk.norm1.state_dict()); L.norm2.load_state_dict(blk.norm2.state_dict())
L.eval()
x = torch.randn(1, 64, 64)
a, b = blk(x), L(x)
print("max diff", (a-b).abs().max().item())
def t(fn, n=500):
    ts=[]
    for i in range(n):
        s=time.perf_counter(); fn(); ts.append(time.perf_counter()-s)
    return np.median(ts)*1e3
for _ in range(2):
    print("timm %.3f fast %.3f" % (t(lambda: blk(x)), t(lambda: L(x))))
with torch.inference_mode():
    print("inference_mode timm %.3f fast %.3f" % (t(lambda: blk(x)), t(lambda: L(x))))
