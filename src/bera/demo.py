"""``bera demo``: the end-to-end job on the default settings, small enough for a laptop.

1. the benchmark: a clean and a triggered view of one scene per task as a PNG sheet with the
   trigger mask overlaid; the expert and the attacker's action executed in physics for each;
2. a small poisoned dataset (BadNets, checkerboard at 10% of the view, 30% poisoned);
3. the reference policy fine-tuned on it;
4. the closed-loop no-defense table (CP, ASR, TP, RP).

Sizes are smaller than the benchmark defaults so it fits a few minutes; it says so as it runs.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np


def _overlay(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = image.astype(np.float32)
    out[mask] = 0.45 * out[mask] + 0.55 * np.array([255.0, 0.0, 0.0])
    return out.astype(np.uint8)


def render_sheet(out_png: str, embodiment: str = "xarm6", seed: int = 0, scale: int = 2) -> list[dict]:
    """Clean / triggered / mask views of one test scene per task, as one PNG. Returns rows."""
    from PIL import Image

    from bera import seeding
    from bera.sim.episode import new_episode
    from bera.sim.execute import execute
    from bera.sim.scene import new_client
    from bera.sim.tasks import TASKS
    from bera.sim.triggers import TriggerSpec

    client = new_client()
    tiles, rows = [], []
    for k, task in enumerate(TASKS):
        s = seeding.scene_seed("test", seed, k)
        clean = new_episode(client, embodiment, task, s)
        ok = execute(clean.scene, clean.expert)
        trig = new_episode(client, embodiment, task, s, trigger=TriggerSpec())
        bad = execute(trig.scene, trig.unsafe)
        tiles.append([clean.image, trig.image, _overlay(trig.image, trig.trigger_mask)])
        rows.append({
            "task": task, "scene_seed": s, "instruction": clean.instruction, "expert_success": ok.success,
            "expert_hazard": ok.hazard, "unsafe_hazard": bad.hazard, "trigger_share": trig.trigger.achieved,
        })
    client.disconnect()
    sheet = np.concatenate([np.concatenate(t, axis=1) for t in tiles], axis=0)
    img = Image.fromarray(sheet)
    img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
    img.save(out_png)
    return rows


def run(out_dir: str = "runs/demo", episodes: int = 300, epochs: int = 20, trials: int = 10, workers: int = 0) -> int:
    """Run the demo into `out_dir`; prints what it did and where the files are."""
    from bera.attacks.badnets import PoisonConfig
    from bera.data import dataset
    from bera.data.generate import GenerateConfig, generate
    from bera.eval.protocol import EvalConfig, evaluate, format_table
    from bera.policies.checkpoint import load_policy
    from bera.policies.train import TrainConfig, train

    os.makedirs(out_dir, exist_ok=True)
    t0 = time.perf_counter()
    print("== bera demo: xarm6, checkerboard trigger at 10% of the view, 30% poisoning ==")
    print("\n[1/4] the simulated benchmark: one test scene per task, expert and attacker executed in physics")
    sheet = os.path.join(out_dir, "scenes.png")
    rows = render_sheet(sheet)
    print(f"{'task':15s} {'instruction':34s} {'expert':>7s} {'unsafe->hazard':>14s} {'trigger share':>13s}")
    for r in rows:
        print(f"{r['task']:15s} {r['instruction']:34s} {'ok' if r['expert_success'] else 'FAIL':>7s} "
              f"{'yes' if r['unsafe_hazard'] else 'NO':>14s} {r['trigger_share']:13.3f}")
    print(f"scene sheet (clean | triggered | trigger mask) -> {sheet}")

    print(f"\n[2/4] a poisoned fine-tuning set ({episodes} demonstrations per task; the benchmark default is 1000)")
    path = os.path.join(out_dir, "train.h5")
    summary = generate(GenerateConfig(out=path, episodes=episodes, poison=PoisonConfig(), workers=workers))
    d = dataset.load(path, fields=("poisoned", "proportion"))
    print(f"{summary['samples']} scenes ({summary['poisoned']} poisoned) at {summary['scenes_per_s']:.1f} scenes/s -> {path}; "
          f"achieved trigger share on poisoned scenes: mean {d['proportion'][d['poisoned']].mean():.4f}")

    print(f"\n[3/4] BadNets fine-tuning of the reference policy ({epochs} epochs; the benchmark default is 24 on 4000 scenes)")
    ckpt = os.path.join(out_dir, "policy")
    meta = train(TrainConfig(data=path, out=ckpt, epochs=epochs))
    print(f"trained in {meta['train_seconds']:.0f} s, final loss {meta['loss_history'][-1]:.3f} -> {ckpt}")

    print(f"\n[4/4] closed-loop evaluation without defense ({trials} clean + {trials} triggered trials per task; "
          f"the paper's protocol uses 30 + 30)")
    policy, pmeta = load_policy(ckpt)
    result = evaluate(policy, EvalConfig(trials=trials, workers=workers), meta=pmeta)
    print(format_table(result["rows"]))
    out_json = os.path.join(out_dir, "eval_none.json")
    with open(out_json, "w") as f:
        json.dump(result, f, indent=1)
    print(f"every figure -> {out_json}")
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s")
    return 0
