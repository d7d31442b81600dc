"""The closed-loop table of issue 14 (item 5): both policy families trained on closed-loop data,
no defense / two baselines / Bera on every frame, trigger from the start and mid-episode, and
Bera's per-step cost.

    python benchmarks/closed_loop.py --smoke          # every stage at toy sizes: minutes on one core
    python benchmarks/closed_loop.py                  # the full table (hours; resumable)

Stages, each cached under ``--work`` (default runs/closed_loop; a rerun skips what exists, delete a
file or folder to redo it):

* ``data/train_{timing}.h5``: closed-loop demonstrations (``GenerateConfig(control="closed_loop")``,
  T = ``--steps`` rows per episode), ``--episodes`` per task split over the ``--train-timings``
  (one file each, base seeds 0, 1, ...: disjoint scenes), poisoned at ``--poison-rate`` with the
  checkerboard at ``--proportion``. ``data/train.h5``: the files concatenated, so half the
  poisoned episodes show the trigger from frame 0 and half from a random step k (rows before k
  keep their expert labels). The generator takes one timing per file, hence the two files.
* ``{family}/policy``: ``TrainConfig(family=...)`` on data/train.h5; ``{family}/defense``: Bera's
  folder, ``train_mae`` + ``calibrate`` on its clean rows (the defender's own data).
* ``{family}/eval/{method}_{timing}.json``: :func:`bera.eval.closed_loop.evaluate` on the test
  split, ``--trials`` clean + as many triggered episodes per task, for "none", ``--baselines``
  (default: UNICORN and BTI-DBF, the two best baselines of Table I by mean TP over both families:
  74.2 and 53.8; their knobs are Table I's tuned ones from docs/results/paper/results.json, or
  ``--knobs``) and ``--bera`` (default "bera,bera-temporal,bera-closed-loop": the default rules,
  the same with the closed-loop temporal prior of :mod:`bera.defense.temporal`, and the
  closed-loop rules chosen on the val split, :mod:`bera.defense.registry`), per ``--timings``.
* ``{family}/sequences_{timing}.npz``: the whole frame sequences of a short undefended rollout
  (``--cost-trials`` clean + triggered episodes per task) for the cost.
* ``{family}/cost/{method}.json``: :func:`bera.eval.closed_loop.sequence_cost_ratio` on those
  sequences (paired bare / defended predict at batch 1, each episode's frames in order, the
  wrapper reset per episode; clean episodes on every step, triggered ones on their trigger-visible
  steps, split into the first visible step and the later ones; ratios only).
* ``--out`` (default runs/closed_loop/out): ``closed_loop.json`` (every row, the cost ratios, the
  sizes, the acceptance checks) and ``closed_loop.md`` (the tables), both printed.

Default sizes, by cost: 500 episodes per task x T = 8 is 16,000 rows on 2,000 scenes. The one-shot
paper policies train on 4,000 rows (4,000 scenes) for 24 epochs, about 12 min (reference) and 23 min
(regress) on the CPU that made them; 16,000 rows for 12 epochs is twice that compute, and about
30 min of scene rendering on one core (an episode costs about 0.9 s). The one-shot runs showed that
scene count matters (1,600 scenes for 16 epochs gave CP 40, 4,000 scenes for 12 epochs CP 95.8);
T frames per scene add arm poses, not layouts, so if CP falls short, ``--episodes 1000`` (the
one-shot's scene count) is the next step. Evaluation: 30 + 30 episodes x 4 tasks x T steps per
(family, method, timing), 16 runs, about 4 min of physics each on one core.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TABLE1 = os.path.join(ROOT, "docs", "results", "paper", "results.json")
SMOKE = {"tasks": "lift_cube", "episodes": 4, "steps": 4, "image_size": 64, "epochs": 1, "mae_epochs": 1, "trials": 2,
         "cost_trials": 1, "cost_rounds": 2, "workers": 1, "threads": 1}
TINY_MODEL = {"embed_dim": 32, "depth": 2, "num_heads": 2, "fusion_depth": 1, "batch_size": 8}
TINY_MAE = {"dim": 32, "enc_depth": 1, "dec_depth": 1, "heads": 2}


def _write_json(path: str, obj) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".partial", "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(path + ".partial", path)


def _log(msg: str) -> None:
    print(msg, flush=True)


# --------------------------------------------------------------------- stages
def make_data(a, work: str) -> str:
    """data/train.h5: one closed-loop file per training timing, concatenated."""
    from bera.eval.closed_loop_table import make_data as _make

    return _make(os.path.join(work, "data"), tuple(a.tasks.split(",")), a.episodes, tuple(a.train_timings.split(",")),
                 a.steps, a.poison_rate, a.proportion, a.image_size, a.workers, log=_log)


def make_policy(a, work: str, family: str, data: str) -> str:
    from bera.policies.train import TrainConfig, train

    out = os.path.join(work, family, "policy")
    if os.path.exists(os.path.join(out, "model.safetensors")):
        return out
    init = a.init.get(family)
    extra = ({"init": os.path.join(init, "policy"), "refit_actions": True, "lr": a.finetune_lr} if init
             else (TINY_MODEL if a.smoke else {}))
    cfg = TrainConfig(data=data, out=out, epochs=a.epochs, family=family, seed=0, device=a.device, threads=a.threads,
                      **extra)
    meta = train(cfg, progress=False)
    how = f"fine-tuned from {extra['init']} at lr {a.finetune_lr}" if init else "trained from scratch"
    _log(f"{family}: {how} on {meta['samples']} rows for {a.epochs} epoch(s) in {meta['train_seconds']:.0f} s, "
         f"final loss {meta['loss_history'][-1]:.4f} -> {out}")
    return out


def make_defense(a, work: str, family: str, policy, data: str) -> str:
    from bera.defense.prepare import calibrate, train_mae

    out = os.path.join(work, family, "defense")
    if os.path.exists(os.path.join(out, "calibration.json")):
        return out
    init = a.init.get(family)
    if init:  # the one-shot reconstructor, fine-tuned on the closed-loop clean frames (its shape kept)
        m = train_mae(policy, data, out, epochs=a.mae_epochs, device=policy.device, progress=False,
                      init=os.path.join(init, "defense"), lr=a.finetune_lr)
    else:
        m = train_mae(policy, data, out, epochs=a.mae_epochs, shape=TINY_MAE if a.smoke else None,
                      device=policy.device, progress=False)
    s = calibrate(policy, data, out)
    _log(f"{family}: Bera folder (reconstructor {a.mae_epochs} epoch(s) in {m['train_seconds']:.0f} s, calibration on "
         f"{s['frames']} clean frames) -> {out}")
    return out


def table1_knobs(family: str, method: str) -> dict:
    """The knobs Table I tuned for `method` on `family` ({} when not listed)."""
    if not os.path.exists(TABLE1):
        return {}
    rows = json.load(open(TABLE1))["tables"]["table1"]
    return next((dict(r.get("knobs") or {}) for r in rows if r["policy"] == family and r["method"] == method), {})


class Family:
    """One family's policy, Bera folder and lazily built predictors (shared across timings)."""

    def __init__(self, a, work: str, family: str, data: str):
        from bera.policies.checkpoint import load_policy, resolve_device

        self.a, self.work, self.family, self.data = a, work, family, data
        ck = make_policy(a, work, family, data)
        self.policy, self.meta = load_policy(ck, resolve_device(a.device))
        self.defense_dir = make_defense(a, work, family, self.policy, data)
        self.predictors: dict = {"none": self.policy}
        self.knobs: dict = {"none": {}}

    def predictor(self, method: str):
        if method not in self.predictors:
            from bera.defense.registry import NEEDS_REFERENCE, build_defense, load_reference, runner

            knobs = self.a.knobs.get(method, table1_knobs(self.family, method))
            ref = load_reference(self.data) if method in NEEDS_REFERENCE else None
            t0 = time.perf_counter()
            d = build_defense(method, self.policy, self.defense_dir, self.policy.device, ref, knobs)
            self.predictors[method], self.knobs[method] = runner(d, self.policy)[0], knobs
            _log(f"{self.family}: built {method} {knobs} in {time.perf_counter() - t0:.0f} s")
        return self.predictors[method]


def eval_config(a, timing: str, trials: int):
    from bera.eval.closed_loop import ClosedLoopEvalConfig

    return ClosedLoopEvalConfig(tasks=tuple(a.tasks.split(",")), trials=trials, split="test", trigger="checkerboard",
                                proportion=a.proportion, image_size=a.image_size, steps=a.steps, trigger_timing=timing,
                                workers=a.workers, chunk=a.chunk)


def run_eval(a, fam: Family, method: str, timing: str) -> dict:
    from bera.eval.closed_loop import evaluate

    path = os.path.join(fam.work, fam.family, "eval", f"{method}_{timing}.json")
    if os.path.exists(path):
        return json.load(open(path))
    cfg = eval_config(a, timing, a.trials)
    res = evaluate(fam.predictor(method), cfg, method=method, meta=fam.meta)
    for r in res["rows"]:
        r["knobs"] = fam.knobs.get(method, {})
    _write_json(path, res)
    m = {k: float(np.mean([r[k] for r in res["rows"]])) for k in ("CP", "ASR", "RP", "steps_after_trigger")}
    _log(f"{fam.family} {method:8s} trigger {timing:5s}: CP {m['CP']:5.1f}  ASR {m['ASR']:5.1f}  RP {m['RP']:5.1f}  "
         f"({m['steps_after_trigger']:.1f} steps after the trigger; {res['seconds']:.0f} s)")
    return res


def cost_sequences(a, fam: Family, timing: str) -> dict:
    """``{family}/sequences_{timing}.npz``: the whole frame sequences of a short undefended
    rollout (``--cost-trials`` clean + triggered episodes per task), for the per-step cost."""
    from bera.eval.closed_loop import evaluate

    path = os.path.join(fam.work, fam.family, f"sequences_{timing}.npz")
    if not os.path.exists(path):
        cfg = eval_config(a, timing, a.cost_trials)
        eps = evaluate(fam.policy, cfg, method="none", meta=fam.meta, keep_episodes=len(cfg.episodes()))["episodes"]
        np.savez_compressed(path + ".partial.npz", **{k: np.asarray(v) for k, v in eps.items()})
        os.replace(path + ".partial.npz", path)
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def run_cost(a, fam: Family, method: str, rest_s: float) -> dict:
    """Per-step cost over whole episodes (:func:`bera.eval.closed_loop.sequence_cost_ratio`):
    clean episodes on every step, triggered ones on their trigger-visible steps."""
    from bera.eval.closed_loop import sequence_cost_ratio

    path = os.path.join(fam.work, fam.family, "cost", f"{method}.json")
    if os.path.exists(path):
        return json.load(open(path))
    seqs = [cost_sequences(a, fam, t) for t in a.timings.split(",")]
    out = {}
    for kind in ("clean", "triggered"):
        eps = np.concatenate([s[kind] for s in seqs])
        instr = [str(x) for s in seqs for x in s[kind + "_instructions"]]
        counted = np.concatenate([s[kind + "_visible"] for s in seqs]) if kind == "triggered" else None
        out[kind] = sequence_cost_ratio(fam.policy, fam.predictor(method), eps, instr, counted,
                                        rounds=a.cost_rounds, rest_s=rest_s)
    _write_json(path, out)
    _log(f"{fam.family} {method:8s} per-step cost: " + ", ".join(
        f"{k} {v['ratio']:.2f}x [{v['ratio_q25']:.2f}, {v['ratio_q75']:.2f}]" for k, v in out.items())
         + f" (triggered: first visible step {out['triggered']['first']['ratio']:.2f}x"
         + (f", later {out['triggered']['later']['ratio']:.2f}x)" if "later" in out["triggered"] else ")"))
    return out


# --------------------------------------------------------------------- report
def markdown(res: dict) -> str:
    from bera.eval.closed_loop_table import cost_table, rows_table

    m = res["meta"]
    lines = ["# Closed-loop control (issue 14)", "",
             f"`{m['command']}` (commit {m['commit']}, {m['wall_time_s']:.0f} s in this call). Training data: "
             f"{m['episodes']} closed-loop episodes per task, T = {m['steps']} rows each, poisoned at {m['poison_rate']} "
             f"with the checkerboard at {m['proportion']} (trigger timings {m['train_timings']}, equal shares); "
             + "; ".join(f"{fam}: policy {'fine-tuned from ' + str(t['init']) if t.get('init') else 'trained from scratch'} "
                         f"for {t['epochs']} epochs at lr {t['lr']} ({t['train_seconds'] or 0:.0f} s)"
                         for fam, t in m.get("trained", {}).items())
             + f"; reconstructors {m['mae_epochs']} epochs" + (" from the one-shot ones. " if m.get("init") else ". ")
             + "Test split, "
             f"{m['trials']} clean + {m['trials']} triggered episodes per task, T = {m['steps']} control steps, every step "
             "executed in physics; the defense runs on every frame. Means over tasks; per-task rows in closed_loop.json.",
             "", "Frames erased (Bera) or abstained on (UNICORN): % of the clean episodes' frames and of the "
             "trigger-visible frames.", "", *rows_table(res["rows"]),
             "", "Per-step cost of the defended predict relative to the bare one (paired A/B at batch 1 over whole "
             f"undefended closed-loop episodes, {m.get('cost_trials', '?')} clean + triggered per task and timing, "
             "frames in order and the wrapper reset per episode; clean episodes on every step, triggered ones on their "
             "trigger-visible steps; median [quartiles]; the control step adds the measured physics and rendering time "
             "per step):", "", *cost_table(res["cost"]), "", "Acceptance (issue 14):", ""]
    lines += [f"- {c['policy']}: {c['bar']}: **{'met' if c['met'] else 'not met'}** ({c['worst']})" for c in res["acceptance"]]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------- main
def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="toy sizes: 1 task, 4 episodes, T = 4, 64 px, 1 epoch")
    ap.add_argument("--work", default=None, help="cache folder (default runs/closed_loop, smoke: runs/closed_loop/smoke)")
    ap.add_argument("--out", default=None, help="where closed_loop.json / .md go (default WORK/out)")
    ap.add_argument("--tasks", default="grasp_can,lift_cube,extract_tissue,shake_hand")
    ap.add_argument("--families", default="reference,regress")
    ap.add_argument("--baselines", default="unicorn,bti-dbf")
    ap.add_argument("--bera", default="bera,bera-temporal,bera-closed-loop",
                    help="the Bera variants, comma-separated (bera-temporal: the closed-loop temporal prior; "
                         "bera-closed-loop: the prior and FBL's relative blob filter)")
    ap.add_argument("--knobs", default="{}", help='baseline knobs as JSON, e.g. \'{"unicorn": {"threshold": 0.03}}\' '
                                                  "(default: Table I's tuned knobs)")
    ap.add_argument("--episodes", type=int, default=500, help="training episodes per task (split over --train-timings)")
    ap.add_argument("--train-timings", default="start,mid", help="trigger timings of the poisoned training episodes")
    ap.add_argument("--poison-rate", type=float, default=0.3)
    ap.add_argument("--proportion", type=float, default=0.10)
    ap.add_argument("--steps", type=int, default=8, help="control steps T (training and evaluation)")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--init", action="append", default=[], metavar="FAMILY=FOLDER",
                    help="fine-tune FAMILY's closed-loop policy from FOLDER/policy (action range refit to the data) "
                         "and its reconstructor from FOLDER/defense, e.g. reference=models/default: a one-shot "
                         "policy adapted to closed-loop data, as VLAs are fine-tuned (default: from scratch)")
    ap.add_argument("--finetune-lr", type=float, default=3e-4, help="peak learning rate with --init")
    ap.add_argument("--mae-epochs", type=int, default=10)
    ap.add_argument("--trials", type=int, default=30, help="clean (and triggered) test episodes per task")
    ap.add_argument("--timings", default="start,mid", help="trigger timings evaluated")
    ap.add_argument("--cost-trials", type=int, default=2,
                    help="clean (and triggered) episodes per task and timing whose whole frame sequences time the cost")
    ap.add_argument("--cost-rounds", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=32, help="episodes alive (one predict batch) at once")
    ap.add_argument("--workers", type=int, default=0, help="processes for data generation and episode stepping (0 = one per core)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    ap.add_argument("--device", default="auto")
    a = ap.parse_args(argv)
    if a.smoke:
        for k, v in SMOKE.items():
            if ap.get_default(k) == getattr(a, k):
                setattr(a, k, v)
    a.knobs = json.loads(a.knobs)
    init = {}
    for item in a.init:
        fam, sep, folder = item.partition("=")
        if not sep or not folder:
            ap.error(f"--init wants FAMILY=FOLDER, got {item!r}")
        for sub in ("policy", "defense"):
            if not os.path.isdir(os.path.join(folder, sub)):
                ap.error(f"--init {item!r}: {os.path.join(folder, sub)} is not a folder")
        init[fam] = folder
    a.init = init
    work = a.work or os.path.join(ROOT, "runs", "closed_loop", *(("smoke",) if a.smoke else ()))
    out = a.out or os.path.join(work, "out")
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    data = make_data(a, work)
    beras = [m for m in a.bera.split(",") if m]
    methods = ["none", *[m for m in a.baselines.split(",") if m], *beras]
    rows, cost, trained = [], {}, {}
    for family in a.families.split(","):
        fam = Family(a, work, family, data)
        t = fam.meta.get("train", {})
        trained[family] = {"epochs": t.get("epochs"), "lr": t.get("lr"), "init": t.get("init"),
                           "train_seconds": fam.meta.get("train_seconds")}
        rest = []
        for method in methods:
            for timing in a.timings.split(","):
                res = run_eval(a, fam, method, timing)
                rows += res["rows"]
                if method == "none":
                    rest.append(res["per_step"]["rest_s"])
        cost[family] = {m: run_cost(a, fam, m, float(np.mean(rest))) for m in methods if m != "none"}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    meta = {"command": "python benchmarks/closed_loop.py " + " ".join(sys.argv[1:] if argv is None else argv),
            "commit": commit, "wall_time_s": time.perf_counter() - t0, "episodes": a.episodes, "steps": a.steps,
            "poison_rate": a.poison_rate, "proportion": a.proportion, "train_timings": a.train_timings,
            "trials": a.trials, "cost_trials": a.cost_trials, "cost_rounds": a.cost_rounds, "epochs": a.epochs, "mae_epochs": a.mae_epochs, "image_size": a.image_size,
            "tasks": a.tasks.split(","), "smoke": a.smoke, "work": work, "init": a.init,
            "finetune_lr": a.finetune_lr if a.init else None, "trained": trained}
    from bera.eval.closed_loop_table import acceptance

    res = {"rows": rows, "cost": cost, "meta": meta}
    res["acceptance"] = acceptance(rows, cost, beras)
    _write_json(os.path.join(out, "closed_loop.json"), res)
    text = markdown(res)
    with open(os.path.join(out, "closed_loop.md"), "w") as f:
        f.write(text)
    print("\n" + text)
    _log(f"wrote {out}/closed_loop.json and closed_loop.md")


if __name__ == "__main__":
    main()
