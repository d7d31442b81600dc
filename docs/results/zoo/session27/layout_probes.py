"""Session 27's in-pass timings on the embedded default (run from the repository root, one thread).

    python docs/results/zoo/session27/layout_probes.py stages   # each stage of a clean batch-1 call, x bare
    python docs/results/zoo/session27/layout_probes.py bound    # the bound's products: row by row, transposed, pre-session layout
    python docs/results/zoo/session27/layout_probes.py exact    # a block's exact per-position score: P r against r^T P

Every timing is a median over paired, rotated repeats, each right after a tower pass (the
statistics start out of the caches, as in a defended call). Timing only: nothing here decides.
"""

import sys
import time

import numpy as np
import torch

sys.path.insert(0, "benchmarks")


def setup(n_frames: int):
    from speed import frames, timed_wrap

    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy

    torch.set_num_threads(1)
    policy, _ = load_policy("models/default/policy")
    dp = timed_wrap(build_defense("bera", policy, "models/default/defense"), policy)
    clean, _, instr, _ = frames(n_frames)
    return policy, dp, clean, instr


def rotated(fns: dict, repeats: int, before=None) -> dict:
    """name -> median ms of fn(), the order rotated by one each repeat; `before()` runs untimed ahead of each call."""
    times = {k: [] for k in fns}
    names = list(fns)
    with torch.no_grad():
        for f in fns.values():
            f()
        for r in range(repeats):
            for k in names[r % len(names):] + names[:r % len(names)]:
                if before is not None:
                    before()
                t = time.perf_counter()
                fns[k]()
                times[k].append(time.perf_counter() - t)
    return {k: round(1e3 * float(np.median(v)), 3) for k, v in times.items()}


def stages() -> None:
    policy, dp, clean, instr = setup(8)
    d = dp.defender
    pix, ins = policy.preprocess(clean[:1]), instr[:1]
    res = d.tap.run(pix, d.run_layers, d.afm.layers)
    ms = rotated({"bare": lambda: policy.predict(clean[:1], ins), "defended": lambda: dp.predict(clean[:1], ins),
                  "tap": lambda: d.tap.run(pix, d.run_layers, d.afm.layers), "bound": lambda: d.fbl.bound_features(res.features),
                  "localize": lambda: d.localize(res, None, deferred=True), "frame_alarm": lambda: d.frame_alarm(res.features),
                  "head_fused": lambda: dp._head(res.output, ins)}, 150)
    for k, v in ms.items():
        print(f"{k:12s} {v:8.3f} ms  {v / ms['bare']:.3f} x bare")


def _residuals(d, policy, clean, b):
    from bera.defense import bound as B

    pix = policy.preprocess(clean[:b])
    res = d.tap.run(pix, d.run_layers, d.afm.layers)
    mu, cut, _, _ = B.fused_stats(d.fbl, torch.device("cpu"))
    x = torch.stack([res.features[l] for l in (d.fbl.config.layer, *d.fbl.parts)])
    return pix, res, cut, x - mu[:, None]


def bound() -> None:
    policy, dp, clean, _ = setup(32)
    d = dp.defender
    for b in (1, 2, 4, 32):
        pix, _, cut, diff = _residuals(d, policy, clean, b)
        L, _, m, dd = diff.shape
        rows = diff.permute(0, 2, 1, 3).reshape(L * m, b, dd)
        old = cut.transpose(1, 2).contiguous()  # (P, d, k): the layout before session 27
        ms = rotated({"row_by_row": lambda: torch.bmm(cut, rows.transpose(1, 2)).square().sum(1),
                      "transposed": lambda: torch.bmm(rows, cut.transpose(1, 2)).square().sum(-1),
                      "old_layout": lambda: torch.bmm(rows, old).square().sum(-1)}, 40,
                     before=lambda: d.tap.run(pix, d.run_layers, d.afm.layers))
        print(b, "frames:", ms)


def exact() -> None:
    policy, dp, clean, _ = setup(8)
    d = dp.defender
    prec, mu = d.fbl.prec, d.fbl.mu
    for b in (1, 2, 4, 8):
        pix, res, _, _ = _residuals(d, policy, clean, b)
        r = res.features[d.fbl.config.layer] - mu
        cols = r.permute(1, 2, 0)
        ms = rotated({"P_r": lambda: torch.linalg.vecdot(torch.bmm(prec, cols), cols, dim=1),
                      "rT_P": lambda: torch.linalg.vecdot(torch.bmm(r.transpose(0, 1), prec).transpose(0, 1), r)}, 40,
                     before=lambda: d.tap.run(pix, d.run_layers, d.afm.layers))
        print(b, "frames:", ms)


if __name__ == "__main__":
    {"stages": stages, "bound": bound, "exact": exact}[sys.argv[1] if len(sys.argv) > 1 else "stages"]()
