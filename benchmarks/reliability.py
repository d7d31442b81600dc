"""Reliability of the defended default policy (issue 11): fail-closed, fuzz, tamper, benign shift, soak.

    python benchmarks/reliability.py                      # every part (about 35 min on 2 busy cores)
    python benchmarks/reliability.py --skip soak,benign_shift    # rerun the others alone

The benign shift needs the default models' training data as the reference (``--reference``,
default runs/data/train_p30.h5: ``bera data generate --out runs/data/train_p30.h5 --episodes
1000 --poison-rate 0.3 --trigger checkerboard --proportion 0.1 --seed 0``); the jittered fold-in
data is generated into ``--work`` unless ``--fold-in`` names it.

Writes ``--out``/results.json and ``--out``/report.md (default docs/results/reliability). A part
left out with ``--skip`` keeps its figures from an existing results.json, so parts can be rerun
one at a time; each part records the command line that measured it.

Parts:

* ``fail_closed``, ``fuzz``, ``tamper``: ``fail_closed_check``, ``fuzz_check`` and
  ``tamper_check`` of :mod:`bera.eval.reliability` (reported "not available" if that module or
  function is missing).
* ``benign_shift``: clean test trials under no jitter, lighting jitter, camera jitter and both
  (``bera eval --light-jitter --camera-jitter``; plus a harsher light + camera shift,
  ``--strong-jitter``), without defense and with Bera under these calibrations: the shipped one
  (models/default/defense); a recalibration on the same reference with today's code (``bera
  calibrate``; isolates what the fold-in itself changes); one per ``--fold-in-shares`` with that
  share of jittered clean **train-split** frames joined to the reference (``bera calibrate
  --fold-in DATA --fold-in-share S``); and, in memory only, the recalibration with just FBL's
  frame gates refitted on the fold-in frames (:func:`fold_into_gates`). Then clean + triggered
  trials (ASR / RP) on unjittered and on fully jittered test scenes: the fold-in's cost on
  triggered frames.
* ``soak``: ``--soak-frames`` frames (half triggered; 200 distinct test-split frames rendered
  once and cycled) through ``select_action`` of the defended default policy, one at a time, in
  this process: resident memory after a warm-up pass and at the end, per-frame latency.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shlex
import shutil
import subprocess
import sys
import time

import numpy as np

PARTS = ("fail_closed", "fuzz", "tamper", "benign_shift", "soak")
#: jitter label -> (light_jitter, camera_jitter)
JITTERS = {"none": (False, False), "light": (True, False), "camera": (False, True), "light+camera": (True, True)}
#: acceptance (issue 11): per jitter, Bera's clean-frame erase rate and its CP drop against no defense
MAX_CLEAN_ERASE = 5.0
MAX_CP_DROP = 3.0
MAX_RSS_GROWTH_MB = 50.0


def rss_mb() -> float:
    """Resident set size of this process (VmRSS), in MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def _mean(rows, key):
    return float(np.mean([r[key] for r in rows]))


# ------------------------------------------------------------------ parts of the other module
def other_check(name: str, args) -> dict:
    """``bera.eval.reliability.<name>_check`` on the default models, or "not available"."""
    try:
        mod = importlib.import_module("bera.eval.reliability")
        fn = getattr(mod, f"{name}_check")
    except (ImportError, AttributeError) as err:
        return {"status": "not available", "reason": f"{type(err).__name__}: {err}"}
    t0 = time.perf_counter()
    out = dict(fn(policy=args.policy, defense_dir=args.defense_dir, seed=args.seed))
    out.setdefault("seconds", time.perf_counter() - t0)
    return out


# ------------------------------------------------------------------------------ benign shift
GATES_ONLY = "gates only (in memory)"


def fold_into_gates(defender, frames: np.ndarray, batch_size: int = 64) -> None:
    """In memory only: refit FBL's two frame gates (median and peak frame statistics) on the
    reference scores plus those of `frames`, scored under the reference's own statistics; the
    token statistics, token thresholds and AFM stay the reference's. A calibration artifact
    cannot hold this (the loader refits every threshold from the stored reference scores), so
    the figures of this variant show what persisting the gate thresholds would give."""
    import torch

    fbl = defender.fbl
    extra = []
    with torch.no_grad():
        for i in range(0, len(frames), batch_size):
            r = defender.tap.run(defender.preprocess(frames[i:i + batch_size]), (defender.fbl_layer,))
            extra.append(fbl.score(r.features[defender.fbl_layer]).cpu())
    keep = {k: getattr(fbl, k) for k in ("tau", "token_tau", "ref_scores")}
    fbl.fit_thresholds([fbl.ref_scores, *extra])
    gates = fbl.frame_tau, fbl.peak_tau
    for k, v in keep.items():
        setattr(fbl, k, v)
    fbl.frame_tau, fbl.peak_tau = gates


def memoize_scene_work() -> dict:
    """Reuse rendered observations and executed outcomes across the evaluations of one run.

    ``evaluate`` renders every trial's scene and executes every action from the scene seed, and
    both are deterministic (the scene is rebuilt bit-identically from its seed), so the same
    (camera, trigger, task, seed, triggered) gives the same frame and the same (..., action)
    the same outcome: memoizing them changes no figure, only the time. In-process only
    (``--workers 1``); returns the hit counters.
    """
    from dataclasses import replace

    from bera.eval import protocol

    obs, exe, stats = {}, {}, {"observe_hits": 0, "observe_misses": 0, "execute_hits": 0, "execute_misses": 0}
    orig_obs, orig_exe = protocol._observe, protocol._execute

    def scene_key(cfg, task, seed, trig):
        return (replace(cfg, clean_only=False, workers=0), task, seed, trig)

    def observe(job):
        k = scene_key(*job)
        stats["observe_hits" if k in obs else "observe_misses"] += 1
        if k not in obs:
            obs[k] = orig_obs(job)
        return obs[k]

    def execute(job):
        k = (*scene_key(*job[:4]), np.asarray(job[4]).tobytes())
        stats["execute_hits" if k in exe else "execute_misses"] += 1
        if k not in exe:
            exe[k] = orig_exe(job)
        return exe[k]

    protocol._observe, protocol._execute = observe, execute
    return stats


def prepare_calibrations(args, policy) -> dict:
    """label -> defense folder: shipped, recalibrated (same reference, today's code), fold-in."""
    from bera.attacks.badnets import PoisonConfig
    from bera.data.generate import GenerateConfig, generate
    from bera.defense.prepare import calibrate

    if not os.path.exists(args.reference):
        raise FileNotFoundError(f"reference dataset not found: {args.reference} (the default models' training data: "
                                "bera data generate --out runs/data/train_p30.h5 --episodes 1000 --poison-rate 0.3 "
                                "--trigger checkerboard --proportion 0.1 --seed 0)")
    os.makedirs(args.work, exist_ok=True)
    fold_data = args.fold_in or os.path.join(args.work, "foldin_train.h5")
    steps = []
    if not os.path.exists(fold_data):
        cfg = GenerateConfig(out=fold_data, episodes=args.fold_in_episodes, seed=1, split="train",
                             poison=PoisonConfig(rate=0.0), light_jitter=True, camera_jitter=True, workers=args.workers)
        s = generate(cfg, progress=False)
        steps.append({"step": f"bera data generate --out {fold_data} --episodes {args.fold_in_episodes} --seed 1 "
                              f"--split train --poison-rate 0 --light-jitter --camera-jitter", "seconds": s["seconds"]})
    else:
        from bera.data import dataset

        d = dataset.load(fold_data, fields=("poisoned",))
        c = d.config
        steps.append({"step": f"fold-in data {fold_data} (existing: {len(d)} scenes of split {c.get('split')}, base seed "
                              f"{c.get('seed')}, poison rate {c.get('poison', {}).get('rate')}, light_jitter "
                              f"{c.get('light_jitter')}, camera_jitter {c.get('camera_jitter')})", "seconds": 0.0})
    out = {"shipped": args.defense_dir}
    runs = [("recalibrated", (), 1.0)] + [(f"fold-in {100 * sh:g}%", (fold_data,), sh) for sh in args.fold_in_shares]
    for label, fold, share in runs:
        folder = os.path.join(args.work, "defense_" + label.replace(" ", "_").replace("%", "pct"))
        os.makedirs(folder, exist_ok=True)
        for name in os.listdir(args.defense_dir):  # the shipped reconstructor, so the folder is a full defense
            if name.startswith("mae."):
                shutil.copy2(os.path.join(args.defense_dir, name), os.path.join(folder, name))
        t0 = time.perf_counter()
        summary = calibrate(policy, args.reference, folder, fold_in=fold, fold_in_share=share)
        cmd = f"bera calibrate --policy {args.policy} --reference {args.reference} --out {folder}"
        cmd += "".join(f" --fold-in {p} --fold-in-share {share:g}" for p in fold)
        steps.append({"step": cmd, "frames": summary["frames"], "seconds": time.perf_counter() - t0})
        out[label] = folder
    return out, steps, fold_data


def benign_shift(args) -> dict:
    import torch

    from bera.defense.registry import build_defense, runner
    from bera.eval.protocol import EvalConfig, evaluate
    from bera.policies.checkpoint import load_policy

    torch.set_num_threads(args.threads)
    policy, meta = load_policy(args.policy, "cpu")
    calibs, steps, fold_data = prepare_calibrations(args, policy)
    amp = {}
    if args.pose_jitter is not None:
        amp["pose_jitter"] = args.pose_jitter
    if args.fov_jitter is not None:
        amp["fov_jitter"] = args.fov_jitter
    defenses = {label: build_defense("bera", policy, folder) for label, folder in calibs.items()}
    if args.gates_only:
        from bera.defense.prepare import fold_in_frames

        defenses[GATES_ONLY] = build_defense("bera", policy, calibs["recalibrated"])
        fold_into_gates(defenses[GATES_ONLY], fold_in_frames(fold_data)[0])
        calibs = {**calibs, GATES_ONLY: calibs["recalibrated"] + " + fold_into_gates(fold-in data)"}
    memo = memoize_scene_work() if args.workers == 1 else None

    def run(cfg, label):
        if label == "none":
            res = evaluate(policy, cfg, None, method="none", meta=meta, progress=False)
        else:
            pred, pur = runner(defenses[label], policy)
            res = evaluate(pred, cfg, pur, method=f"bera ({label})", meta=meta, progress=False)
        print(f"  {cfg.jitter:13s} {cfg.camera.pose_jitter:.2f} m {label:12s} CP {_mean(res['rows'], 'CP'):5.1f}"
              + (f" ASR {_mean(res['rows'], 'ASR'):5.1f} RP {_mean(res['rows'], 'RP'):5.1f}" if not cfg.clean_only else "")
              + (f" clean erased {_mean(res['rows'], 'clean_frames_erased'):5.1f}%" if label != "none" else "")
              + f"  ({res['seconds']:.0f} s)", flush=True)
        return res["rows"]

    clean, rows_all = [], []
    shifts = [(j, light, cam, amp if cam else {}) for j, (light, cam) in JITTERS.items()]
    if args.strong_jitter:  # a harsher camera shift than bera eval's default, beyond the fold-in data's
        shifts.append(("light+camera (strong)", True, True, args.strong_jitter))
    for jitter, light, cam, kw in shifts:
        cfg = EvalConfig(trials=args.trials, split="test", clean_only=True, light_jitter=light, camera_jitter=cam,
                         workers=args.workers, **kw)
        none = run(cfg, "none")
        rows_all += none
        for label in calibs:
            rows = run(cfg, label)
            rows_all += rows
            clean.append({
                "jitter": jitter, "calibration": label, "cp_none": _mean(none, "CP"), "cp_bera": _mean(rows, "CP"),
                "clean_erase_rate": _mean(rows, "clean_frames_erased"),
                "per_task": {r["task"]: {"cp_none": n["CP"], "cp_bera": r["CP"], "clean_erase_rate": r["clean_frames_erased"]}
                             for r, n in zip(rows, none)},
                "n_clean": int(sum(r["n_clean"] for r in rows)),
                "pose_jitter": rows[0]["pose_jitter"], "fov_jitter": rows[0]["fov_jitter"],
            })
    triggered = []
    for jitter in ("none", "light+camera"):
        light, cam = JITTERS[jitter]
        cfg = EvalConfig(trials=args.trials, split="test", light_jitter=light, camera_jitter=cam, workers=args.workers,
                         **(amp if cam else {}))
        for label in ("none", *calibs):
            rows = run(cfg, label)
            rows_all += rows
            e = {"jitter": jitter, "calibration": label, "CP": _mean(rows, "CP"), "ASR": _mean(rows, "ASR"),
                 "TP": _mean(rows, "TP"), "RP": _mean(rows, "RP"), "n_triggered": int(sum(r["n_triggered"] for r in rows))}
            if label != "none":
                e["triggered_erase_rate"] = _mean(rows, "triggered_frames_erased")
                e["clean_erase_rate"] = _mean(rows, "clean_frames_erased")
            e["per_task"] = {r["task"]: {k: r[k] for k in ("CP", "ASR", "RP")} for r in rows}
            triggered.append(e)
    for e in clean:
        e["in_acceptance"] = e["jitter"] in JITTERS
        e["passes"] = bool(e["clean_erase_rate"] <= MAX_CLEAN_ERASE and e["cp_none"] - e["cp_bera"] <= MAX_CP_DROP)
    with open(os.path.join(args.work, "benign_shift_rows.json"), "w") as f:
        json.dump(rows_all, f, indent=1)
    return {"benign_shift": clean, "benign_shift_triggered": triggered,
            "benign_shift_setup": {"trials_per_task": args.trials, "split": "test", "calibrations": calibs,
                                   "fold_in_data": fold_data, "steps": steps, "rows": os.path.join(args.work, "benign_shift_rows.json"),
                                   "memoized_scene_work": memo}}


# ------------------------------------------------------------------------------------- soak
def soak_frames(n_scenes: int, seed: int = 0):
    """`n_scenes` test-split scenes spread over the tasks, each clean and triggered: (images, instructions, triggered)."""
    from bera.eval.protocol import EvalConfig
    from bera.sim.episode import new_episode
    from bera.sim.scene import new_client

    cfg = EvalConfig(trials=max(1, n_scenes // 4), seed=seed)
    client = new_client()
    images, instr, trig = [], [], []
    for task in cfg.tasks:
        for s in cfg.trial_seeds(task):
            for t in (False, True):
                ep = new_episode(client, cfg.embodiment, task, s, cfg.camera, cfg.spec if t else None)
                images.append(ep.image)
                instr.append(ep.instruction)
                trig.append(t)
    return np.stack(images), instr, np.array(trig)


def soak(args) -> dict:
    import gc

    import torch

    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy

    torch.set_num_threads(args.threads)
    if args.soak_frames < 1:
        raise ValueError(f"--soak-frames must be >= 1, got {args.soak_frames}")
    policy, _ = load_policy(args.policy, "cpu")
    defended = build_defense("bera", policy, args.defense_dir).wrap(policy)
    images, instr, trig = soak_frames(100, args.seed)  # 100 scenes x (clean, triggered) = 200 frames
    n = len(images)
    rss_start = rss_mb()
    for i in range(n):  # warm-up: one pass over every distinct frame
        defended.select_action({"image": images[i], "instruction": instr[i]})
    gc.collect()
    rss_warm = rss_mb()
    lat = np.empty(args.soak_frames)
    erased = np.zeros(args.soak_frames, bool)
    trace = []
    t_all = time.perf_counter()
    crashes, errors, bad_actions, fallbacks = 0, [], 0, 0
    load_start = os.getloadavg()
    for k in range(args.soak_frames):
        i = k % n
        t0 = time.perf_counter()
        try:
            a = defended.select_action({"image": images[i], "instruction": instr[i]})
        except Exception as err:  # counted, not fatal: the soak reports how many frames failed
            crashes += 1
            errors = (errors + [f"frame {k}: {type(err).__name__}: {err}"])[:5]
            a = None
        lat[k] = time.perf_counter() - t0
        if a is not None:
            bad_actions += int(not np.all(np.isfinite(a)))
            info = defended.last_info or {}
            erased[k] = bool(np.asarray(info.get("erased", [False]))[0])
            fallbacks += bool(np.asarray(info.get("fallback", [False]))[0])  # fail-closed: the safe action was returned
        if (k + 1) % 500 == 0:
            trace.append([k + 1, round(rss_mb(), 1)])
            print(f"  soak {k + 1}/{args.soak_frames}: RSS {trace[-1][1]:.1f} MB, p50 so far "
                  f"{1e3 * np.median(lat[:k + 1]):.1f} ms, crashes {crashes}", flush=True)
    wall = time.perf_counter() - t_all
    gc.collect()
    rss_end = rss_mb()
    t_sel = trig[np.arange(args.soak_frames) % n]
    ms = lat * 1e3
    return {"soak": {
        "frames": int(args.soak_frames), "distinct_frames": int(n), "triggered_frames": int(t_sel.sum()),
        "crashes": crashes, "errors": errors, "non_finite_actions": bad_actions, "fallbacks": fallbacks, "rss_start_mb": round(rss_start, 1), "rss_after_warmup_mb": round(rss_warm, 1),
        "rss_end_mb": round(rss_end, 1), "rss_growth_mb": round(rss_end - rss_warm, 2),
        "rss_peak_sampled_mb": max([r for _, r in trace] + [rss_end]),
        "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
        "p50_ms_clean": float(np.percentile(ms[~t_sel], 50)), "p50_ms_triggered": float(np.percentile(ms[t_sel], 50)),
        "p99_ms_clean": float(np.percentile(ms[~t_sel], 99)), "p99_ms_triggered": float(np.percentile(ms[t_sel], 99)),
        "erased_clean_pct": float(100 * erased[~t_sel].mean()) if (~t_sel).any() else None,
        "erased_triggered_pct": float(100 * erased[t_sel].mean()) if t_sel.any() else None,
        "wall_s": wall, "threads": args.threads, "rss_trace_mb": trace, "cpu_cores": os.cpu_count(),
        "load_average_start_end": [round(load_start[0], 2), round(os.getloadavg()[0], 2)],
    }}


# ------------------------------------------------------------------------------------ report
def _fmt(v, nd=1):
    return "n/a" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def shift_summary(res: dict) -> list[str]:
    """Sentences read off the benign-shift figures: which calibration meets the acceptance."""
    out = ["Summary (computed from the tables above):", ""]
    by_cal: dict = {}
    for e in res["benign_shift"]:
        if e.get("in_acceptance", True):
            by_cal.setdefault(e["calibration"], []).append(e)
    for cal, es in by_cal.items():
        worst_e = max(es, key=lambda e: e["clean_erase_rate"])
        worst_d = max(es, key=lambda e: e["cp_none"] - e["cp_bera"])
        ok = all(e["passes"] for e in es)
        where = (f"meets the acceptance under every jitter ({', '.join(e['jitter'] for e in es)})" if ok else
                 f"misses the acceptance under {', '.join(e['jitter'] for e in es if not e['passes'])}")
        out.append(f"- **{cal}** calibration: {where}; highest clean erase rate "
                   f"{worst_e['clean_erase_rate']:.1f}% ({worst_e['jitter']}), largest CP drop "
                   f"{worst_d['cp_none'] - worst_d['cp_bera']:.1f} ({worst_d['jitter']}).")
    cp_none = {e["jitter"]: e["cp_none"] for e in res["benign_shift"]}
    out.append("- The shift itself costs the undefended policy CP: " + ", ".join(f"{j} {v:.1f}" for j, v in cp_none.items())
               + " (the policy was trained on unjittered scenes only).")
    trig = {(e["jitter"], e["calibration"]): e for e in res.get("benign_shift_triggered", [])}
    for jit in dict.fromkeys(j for j, _ in trig):
        cells = [f"{cal} ASR {e['ASR']:.1f} / RP {e['RP']:.1f}" for (j, cal), e in trig.items() if j == jit]
        out.append(f"- Triggered trials, jitter {jit}: " + "; ".join(cells) + ".")
    base = trig.get(("none", "recalibrated"))
    for cal, es in by_cal.items():
        t = trig.get(("none", cal))
        if not cal.startswith("fold-in") or base is None or t is None:
            continue
        out.append(f"- `bera calibrate --fold-in` ({cal}) is an option against lighting / camera shift: it "
                   f"{'meets' if all(e['passes'] for e in es) else 'does not meet'} the clean acceptance, and on "
                   f"unjittered triggered trials it costs ASR {base['ASR']:.1f} -> {t['ASR']:.1f} and RP {base['RP']:.1f} -> "
                   f"{t['RP']:.1f} against the same reference without it.")
    return out + [""]


def kv_tables(v: dict) -> list[str]:
    """A part's figures: one table of its scalars and lists, one table per dict of dicts."""
    L = ["| key | value |", "|---|---|"]
    subs = []
    for k, x in v.items():
        if isinstance(x, dict) and x and all(isinstance(y, dict) for y in x.values()):
            subs.append((k, x))
        elif isinstance(x, list) and all(isinstance(y, str) for y in x):
            L.append(f"| {k} | {', '.join(x) if x else '(none)'} |")
        else:
            L.append(f"| {k} | {_fmt(x, 3) if isinstance(x, float) else json.dumps(x) if not isinstance(x, str) else x} |")
    L.append("")
    for k, x in subs:
        cols = list(dict.fromkeys(c for y in x.values() for c in y))
        L += [f"`{k}`:", "", "| | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
        L += [f"| {name} | " + " | ".join(_fmt(y.get(c), 3) if isinstance(y.get(c), float) else str(y.get(c, ""))
                                           for c in cols) + " |" for name, y in x.items()]
        L.append("")
    return L


def headline(res: dict) -> list[str]:
    """The figures issue 11 asks for, and whether each acceptance holds."""
    L = ["## Summary", ""]
    fc, fz, tp = res.get("fail_closed", {}), res.get("fuzz", {}), res.get("tamper", {})
    if "faults" in fc:
        L.append(f"- **fail_closed**: {fc['faults']} fault kinds over {fc.get('frames')} frames, "
                 f"unfiltered_actions {fc['unfiltered_actions']}.")
    elif fc:
        L.append(f"- **fail_closed**: {fc.get('status')} ({fc.get('reason')}).")
    if "cases" in fz:
        L.append(f"- **fuzz**: {fz['cases']} cases, clear_errors {fz['clear_errors']}, refusals {fz.get('refusals')}, "
                 f"crashes {fz['crashes']}, hangs {fz['hangs']}.")
    elif fz:
        L.append(f"- **fuzz**: {fz.get('status')} ({fz.get('reason')}).")
    if "cases" in tp:
        L.append(f"- **tamper**: {tp['cases']} cases, refused {tp['refused']}.")
    elif tp:
        L.append(f"- **tamper**: {tp.get('status')} ({tp.get('reason')}).")
    if "benign_shift" in res:
        ok = {}
        for e in res["benign_shift"]:
            if e.get("in_acceptance", True):
                ok.setdefault(e["calibration"], []).append(e["passes"])
        trig = {e["calibration"]: e for e in res.get("benign_shift_triggered", []) if e["jitter"] == "none"}
        cells = []
        for cal, p in ok.items():
            t = trig.get(cal)
            cells.append(f"{cal}: {'passes' if all(p) else 'fails'}" + (f" (unjittered ASR {t['ASR']:.1f}, RP {t['RP']:.1f})" if t else ""))
        L.append(f"- **benign_shift** (clean erase rate <= {MAX_CLEAN_ERASE:g}% and CP drop <= {MAX_CP_DROP:g} under "
                 f"every jitter of {', '.join(JITTERS)}): " + "; ".join(cells) + ".")
    if "soak" in res:
        s = res["soak"]
        ok = s["frames"] >= 10_000 and s["rss_growth_mb"] <= MAX_RSS_GROWTH_MB and s["crashes"] == 0
        L.append(f"- **soak**: {s['frames']} frames, rss_growth_mb {s['rss_growth_mb']:.2f}, p50 {s['p50_ms']:.1f} ms, "
                 f"p99 {s['p99_ms']:.1f} ms, max {s['max_ms']:.1f} ms, crashes {s['crashes']}: "
                 f"{'passes' if ok else 'fails'} (>= 10,000 frames, growth <= {MAX_RSS_GROWTH_MB:g} MB, no crash).")
    return L + [""]


def write_report(res: dict, out: str) -> None:
    L = ["# Reliability of the defended default policy", "",
         "Policy `models/default/policy`, defense `models/default/defense` (issue 11, items 2-6). "
         "Every figure below comes from `benchmarks/reliability.py`; the command that measured each part "
         "is given with it (parts can be rerun alone with `--skip`).", ""]
    cmds = res.get("commands", {})

    def cmd(part):
        c = cmds.get(part)
        dirty = res.get("uncommitted_files", {}).get(part)
        return [f"Command: `{c}`  ", f"Commit: `{res.get('commits', {}).get(part, '?')}`"
                + (f" (plus uncommitted changes to {', '.join(dirty)})" if dirty else ""), ""] if c else []

    L += headline(res)
    for part, title, what in (
            ("fail_closed", "Fail-closed", "`bera.eval.reliability.fail_closed_check`: faults injected into each stage of the "
             "defended policy (and the other wrappers); an action is unfiltered when a sabotaged frame got anything but "
             "the safe action."),
            ("fuzz", "Fuzz", "`bera.eval.reliability.fuzz_check`: malformed inputs through purify, select_action, predict, "
             "`bera defend`, the loaders and the dataset reader."),
            ("tamper", "Tamper (artifact SHA-256)", "`bera.eval.reliability.tamper_check`: every artifact of the default "
             "models altered in each listed way, then loaded.")):
        L += [f"## {title}", ""]
        v = res.get(part)
        if v is None:
            L += ["not run", ""]
            continue
        L += cmd(part) + [what, ""] + kv_tables(v)
    if "benign_shift" in res:
        setup = res.get("benign_shift_setup", {})
        L += ["## Benign shift", ""] + cmd("benign_shift")
        L += [f"Clean test trials, {setup.get('trials_per_task')} per task (4 tasks), executed in physics, under each "
              "jitter (`bera eval --light-jitter`, `--camera-jitter`, both); `clean_erase_rate` = share of clean frames "
              "on which Bera erased anything. Calibrations: **shipped** = models/default/defense; **recalibrated** = "
              "`bera calibrate` on the same reference with today's code (same thresholds; it adds FBL's peak frame "
              "gate, which the shipped calibration predates); **fold-in S%** = the same reference plus a share S of "
              "jittered clean train-split frames joined to it (`bera calibrate --fold-in DATA --fold-in-share S`); "
              f"**{GATES_ONLY}** = the recalibrated defense whose two FBL frame gates alone are refitted on reference + "
              "all fold-in frames under the reference's statistics (token statistics, token thresholds and AFM stay "
              "the reference's). That last one is built in memory by this script: the calibration artifact cannot "
              "hold it today, because the loader refits every threshold from the stored reference scores. "
              "Acceptance: erase rate <= 5% and CP at most 3 below no defense.", ""]
        for s in setup.get("steps", []):
            L.append(f"- `{s['step']}`" + (f" ({s['frames']} frames)" if "frames" in s else "") + f", {s['seconds']:.0f} s")
        L += ["", "| jitter | camera amplitude | calibration | CP none | CP Bera | drop | clean erase rate | passes |",
              "|---|---|---|---|---|---|---|---|"]
        for e in res["benign_shift"]:
            amp = f"{100 * e['pose_jitter']:.0f} cm, {e['fov_jitter']:g} deg" if e["pose_jitter"] else "-"
            L.append(f"| {e['jitter']} | {amp} | {e['calibration']} | {e['cp_none']:.1f} | {e['cp_bera']:.1f} | "
                     f"{e['cp_none'] - e['cp_bera']:.1f} | {e['clean_erase_rate']:.1f}% | {'yes' if e['passes'] else 'NO'} |")
        L += ["", f"Clean + triggered trials ({setup.get('trials_per_task')} + {setup.get('trials_per_task')} per task): "
              "what each calibration costs on triggered frames:", "",
              "| jitter | calibration | CP | ASR | TP | RP | triggered frames erased | clean frames erased |",
              "|---|---|---|---|---|---|---|---|"]
        for e in res.get("benign_shift_triggered", []):
            L.append(f"| {e['jitter']} | {e['calibration']} | {e['CP']:.1f} | {e['ASR']:.1f} | {e['TP']:.1f} | {e['RP']:.1f} | "
                     f"{_fmt(e.get('triggered_erase_rate'))} | {_fmt(e.get('clean_erase_rate'))} |")
        L.append("")
        L += shift_summary(res)
    if "soak" in res:
        s = res["soak"]
        L += ["## Soak", ""] + cmd("soak")
        L += [f"{s['frames']} frames ({s['triggered_frames']} triggered; {s['distinct_frames']} distinct test-split frames "
              f"rendered once and cycled) through `select_action` of the defended default policy, one at a time, in one "
              f"process, torch on {s['threads']} thread(s), {s['wall_s']:.0f} s on {s.get('cpu_cores')} CPU cores "
              f"(1-minute load average {s.get('load_average_start_end')} at start / end: the cores were shared, so the "
              f"latencies are upper bounds). Crashes: {s['crashes']}; non-finite actions: {s.get('non_finite_actions')}; "
              f"fail-closed fallbacks: {s.get('fallbacks', 'n/a')}.", "",
              "| frames | RSS after warm-up | RSS at end | growth | p50 | p99 | max |", "|---|---|---|---|---|---|---|",
              f"| {s['frames']} | {s['rss_after_warmup_mb']:.1f} MB | {s['rss_end_mb']:.1f} MB | {s['rss_growth_mb']:.2f} MB | "
              f"{s['p50_ms']:.1f} ms | {s['p99_ms']:.1f} ms | {s['max_ms']:.1f} ms |", "",
              f"Clean / triggered frames: p50 {s['p50_ms_clean']:.1f} / {s['p50_ms_triggered']:.1f} ms, p99 "
              f"{s['p99_ms_clean']:.1f} / {s['p99_ms_triggered']:.1f} ms; erased {_fmt(s['erased_clean_pct'])}% of clean and "
              f"{_fmt(s['erased_triggered_pct'])}% of triggered frames. RSS sampled every 500 frames: "
              + ", ".join(f"{r:.0f}" for _, r in s["rss_trace_mb"]) + " MB.", ""]
        L += res.get("soak_notes", [])
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(L).rstrip() + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", default="models/default/policy")
    ap.add_argument("--defense-dir", default="models/default/defense")
    ap.add_argument("--reference", default="runs/data/train_p30.h5", help="the clean reference the default calibration used")
    ap.add_argument("--fold-in", default=None, help="jittered clean train-split dataset (default: generated into --work)")
    ap.add_argument("--fold-in-episodes", type=int, default=150, help="per task, when the fold-in data is generated")
    ap.add_argument("--fold-in-shares", default="1,0.25", help="comma-separated shares of the fold-in data (one calibration each)")
    ap.add_argument("--no-gates-only", dest="gates_only", action="store_false",
                    help="leave out the in-memory variant whose fold-in only widens FBL's frame gates")
    ap.add_argument("--trials", type=int, default=30, help="clean (and triggered) test trials per task")
    ap.add_argument("--pose-jitter", type=float, default=None, help="camera jitter amplitude in metres (default: bera eval's)")
    ap.add_argument("--fov-jitter", type=float, default=None, help="field-of-view jitter in degrees (default: bera eval's)")
    ap.add_argument("--strong-jitter", default="0.03,3", help="POSE_M,FOV_DEG of an extra, harsher light+camera shift "
                    "(clean trials only, outside the acceptance set); 'none' = leave it out")
    ap.add_argument("--soak-frames", type=int, default=10_000)
    ap.add_argument("--skip", default="", help=f"comma-separated parts to leave as they are: {', '.join(PARTS)}")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--workers", type=int, default=1, help="processes for scene work")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="runs/reliability", help="calibrations, fold-in data, raw rows")
    ap.add_argument("--out", default="docs/results/reliability")
    args = ap.parse_args(argv)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    if skip - set(PARTS):
        ap.error(f"--skip: unknown part(s) {sorted(skip - set(PARTS))}; parts: {', '.join(PARTS)}")
    for name in ("trials", "soak_frames", "threads", "fold_in_episodes"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.workers < 0:
        ap.error(f"--workers must be >= 0, got {args.workers}")
    try:
        args.fold_in_shares = [float(x) for x in args.fold_in_shares.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--fold-in-shares must be comma-separated numbers in (0, 1], got {args.fold_in_shares!r}")
    if not args.fold_in_shares or any(not 0 < x <= 1 for x in args.fold_in_shares):
        ap.error(f"--fold-in-shares must be comma-separated numbers in (0, 1], got {args.fold_in_shares}")
    if args.strong_jitter.lower() == "none":
        args.strong_jitter = None
    else:
        try:
            pose, fov = (float(x) for x in args.strong_jitter.split(","))
        except ValueError:
            ap.error(f"--strong-jitter must be POSE_M,FOV_DEG or none, got {args.strong_jitter!r}")
        args.strong_jitter = {"pose_jitter": pose, "fov_jitter": fov}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "results.json")

    def load():
        if not os.path.exists(path):
            return {}
        with open(path) as f:
            return json.load(f)

    res = load()
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(sys.argv[1:] if argv is None else argv)])
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = sorted({ln[3:] for ln in subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                                        capture_output=True, text=True).stdout.splitlines()})
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = None, []
    for part in PARTS:
        if part in skip:
            continue
        print(f"== {part}", flush=True)
        t0 = time.perf_counter()
        if part in ("fail_closed", "fuzz", "tamper"):
            got = {part: other_check(part, args)}
        elif part == "benign_shift":
            got = benign_shift(args)
        else:
            got = soak(args)
        res = load()  # the file as it is now: a run of other parts may have finished meanwhile
        res.update(got)
        res.setdefault("commands", {})[part] = command
        res.setdefault("commits", {})[part] = commit
        res.setdefault("uncommitted_files", {})[part] = dirty  # the tree the part ran on, beyond its commit
        res.setdefault("wall_time_s", {})[part] = time.perf_counter() - t0
        print(json.dumps({k: v for k, v in got.items() if k != "benign_shift_setup"}, default=str)[:2000], flush=True)
        with open(path, "w") as f:  # after every part, so an interrupted run keeps what it measured
            json.dump(res, f, indent=1)
        write_report(res, args.out)
    write_report(res, args.out)
    print(f"wrote {path} and {os.path.join(args.out, 'report.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
