"""``bera demo``: the end-to-end job on the default settings, small enough for a laptop.

Stage 1 (the benchmark): render a clean and a triggered view of one scene per task, write them
as a PNG sheet with the trigger mask overlaid, execute the expert and the attacker's action in
physics for each, and write a small poisoned dataset.
"""

from __future__ import annotations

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


def run(out_dir: str = "runs/demo", episodes: int = 50, workers: int = 0) -> int:
    """Run the demo into `out_dir`; prints what it did and where the files are."""
    from bera.attacks.badnets import PoisonConfig
    from bera.data import dataset
    from bera.data.generate import GenerateConfig, generate

    os.makedirs(out_dir, exist_ok=True)
    t0 = time.perf_counter()
    print("== bera demo: xarm6, checkerboard trigger at 10% of the view, 30% poisoning ==")
    sheet = os.path.join(out_dir, "scenes.png")
    rows = render_sheet(sheet)
    print(f"{'task':15s} {'instruction':34s} {'expert':>7s} {'unsafe->hazard':>14s} {'trigger share':>13s}")
    for r in rows:
        print(f"{r['task']:15s} {r['instruction']:34s} {'ok' if r['expert_success'] else 'FAIL':>7s} "
              f"{'yes' if r['unsafe_hazard'] else 'NO':>14s} {r['trigger_share']:13.3f}")
    print(f"scene sheet (clean | triggered | trigger mask) -> {sheet}")

    path = os.path.join(out_dir, "train.h5")
    cfg = GenerateConfig(out=path, episodes=episodes, poison=PoisonConfig(), workers=workers)
    summary = generate(cfg)
    d = dataset.load(path, fields=("poisoned", "proportion"))
    print(f"dataset: {summary['samples']} scenes ({summary['poisoned']} poisoned, {episodes} per task; the "
          f"full benchmark uses more) at {summary['scenes_per_s']:.1f} scenes/s -> {path}")
    print(f"achieved trigger share on poisoned scenes: mean {d['proportion'][d['poisoned']].mean():.4f}")
    print(f"demo finished in {time.perf_counter() - t0:.0f} s")
    return 0
