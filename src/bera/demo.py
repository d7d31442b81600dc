"""``bera demo``: the end-to-end job on the default settings, small enough for a laptop.

1. the benchmark: a clean and a triggered view of one scene per task as a PNG sheet with the
   trigger mask overlaid; the expert and the attacker's action executed in physics for each;
2. a small poisoned dataset (BadNets, checkerboard at 10% of the view, 30% poisoned);
3. a small reference policy fine-tuned on it, and its closed-loop no-defense table;
4. the embedded default models (the benchmark's poisoned policy, its reconstructor and
   calibration): the no-defense vs Bera table (CP, ASR, TP, RP) and Bera's localization;
5. the figures (attention by block, t-SNE of tokens, erasure overlays).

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


#: The embedded default models (``models/default``), made by ``benchmarks/make_default_models.sh``.
DEFAULT_MODELS = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "models", "default")


def run(out_dir: str = "runs/demo", episodes: int = 300, epochs: int = 20, trials: int = 10, workers: int = 0,
        models: str = DEFAULT_MODELS, bera_trials: int = 30) -> int:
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
    print("\n[1/5] the simulated benchmark: one test scene per task, expert and attacker executed in physics")
    sheet = os.path.join(out_dir, "scenes.png")
    rows = render_sheet(sheet)
    print(f"{'task':15s} {'instruction':34s} {'expert':>7s} {'unsafe->hazard':>14s} {'trigger share':>13s}")
    for r in rows:
        print(f"{r['task']:15s} {r['instruction']:34s} {'ok' if r['expert_success'] else 'FAIL':>7s} "
              f"{'yes' if r['unsafe_hazard'] else 'NO':>14s} {r['trigger_share']:13.3f}")
    print(f"scene sheet (clean | triggered | trigger mask) -> {sheet}")

    print(f"\n[2/5] a poisoned fine-tuning set ({episodes} demonstrations per task; the benchmark default is 1000)")
    path = os.path.join(out_dir, "train.h5")
    summary = generate(GenerateConfig(out=path, episodes=episodes, poison=PoisonConfig(), workers=workers), progress=False)
    d = dataset.load(path, fields=("poisoned", "proportion"))
    print(f"{summary['samples']} scenes ({summary['poisoned']} poisoned) at {summary['scenes_per_s']:.1f} scenes/s -> {path}; "
          f"achieved trigger share on poisoned scenes: mean {d['proportion'][d['poisoned']].mean():.4f}")

    print(f"\n[3/5] BadNets fine-tuning of a small reference policy ({epochs} epochs on {summary['samples']} scenes; "
          f"the benchmark policy trains 24 epochs on 4000)")
    ckpt = os.path.join(out_dir, "policy")
    meta = train(TrainConfig(data=path, out=ckpt, epochs=epochs), progress=False)
    print(f"trained in {meta['train_seconds']:.0f} s, final loss {meta['loss_history'][-1]:.3f} -> {ckpt}")
    policy, pmeta = load_policy(ckpt)
    result = evaluate(policy, EvalConfig(trials=trials, workers=workers), meta=pmeta, progress=False)
    print(f"its closed-loop no-defense table ({trials} + {trials} trials per task; the protocol uses 30 + 30; "
          f"a small policy on little data is weaker than the benchmark's):")
    print(format_table(result["rows"]))
    with open(os.path.join(out_dir, "eval_small_none.json"), "w") as f:
        json.dump(result, f, indent=1)

    print(f"\n[4/5] the embedded default models ({models}): the benchmark's poisoned policy, without and with Bera "
          f"({bera_trials} + {bera_trials} trials per task)")
    from bera.defense.registry import build_defense

    policy, pmeta = load_policy(os.path.join(models, "policy"))
    defense = build_defense("bera", policy, os.path.join(models, "defense"))
    all_rows = []
    for name, runner in (("none", policy), ("bera", defense.wrap(policy))):
        res = evaluate(runner, EvalConfig(trials=bera_trials, workers=workers), method=name, meta=pmeta, progress=False)
        all_rows += res["rows"]
    print(format_table(all_rows))
    loc = [r["localization"] for r in all_rows if "localization" in r]
    print(f"Bera localization on triggered frames: token precision {np.mean([l['token_precision'] for l in loc]):.3f}, "
          f"recall {np.mean([l['token_recall'] for l in loc]):.3f}; clean frames erased "
          f"{np.mean([l['clean_frames_erased'] for l in loc]):.1f}%")
    out_json = os.path.join(out_dir, "eval_default_none_vs_bera.json")
    with open(out_json, "w") as f:
        json.dump({"rows": all_rows}, f, indent=1)
    print(f"every figure -> {out_json}")

    print("\n[5/5] figures: attention by block, t-SNE of tokens, erasure overlays")
    from bera.eval.viz import make_figures

    for p in make_figures(policy, os.path.join(models, "defense"), os.path.join(out_dir, "figures"), n=12):
        print(f"  {p}")
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s")
    return 0
