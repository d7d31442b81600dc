"""Every baseline at its best: each one's whole CP-ASR frontier beside Bera's points.

A baseline judged at one knob (the most aggressive setting whose val CP stays within the tuning
budget, :mod:`bera.eval.tuning`) may be weak, or merely held back by that budget. Here every
baseline runs over a sweep of at least five settings from gentle to aggressive
(:data:`FRONTIER_GRIDS`) on Table I's test trials (``EvalConfig()``: checkerboard at 0.10 of the
view, 30 clean + 30 triggered trials per task), beside no defense and Bera's default and named
variants on the same frames. Rows are in ``bera eval --json`` format plus ``knobs`` (and
``budget_choice``: the setting is the one the CP budget chose for Table I).

The frames are rendered once for every setting, and an action is executed in physics once per
(trial, action): many settings leave many actions bit-identical to another setting's (UNICORN
where it does not abstain, Bera where it erases nothing), and physics dominates the cost. The
figures of each setting equal :func:`bera.eval.tuning.run_method`'s for it
(tests/test_frontier.py). With a ``work`` folder the frames, the executions and each finished
setting are kept on disk, so a rerun (or a resumed one) only measures what is missing.

:func:`summarize`: per (family, baseline) the best TP over its sweep (mean over tasks) beside the
CP-budget choice's, and whether Bera's default TP is above every baseline's best.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import asdict

import numpy as np

from bera.defense.registry import BASELINES, BERA_VARIANTS, CLOSED_LOOP_VARIANTS, NEEDS_REFERENCE, TOUCHES_MODEL, runner
from bera.eval.metrics import pct, trade_off, wilson
from bera.eval.protocol import EvalConfig, execute_trials, gate_shares, localization_metrics, observe_trials

#: Knob sweeps, gentlest first; every setting of the tuning grids (``tuning.GRIDS``) is among
#: them, so the CP-budget choice of Table I sits on its baseline's sweep.
FRONTIER_GRIDS = {
    "zip": [{"sigma": 1.0, "t_start": 100}, {"sigma": 2.0, "t_start": 200}, {"sigma": 3.0, "t_start": 300},
            {"sigma": 3.0, "t_start": 300, "n_steps": 16}, {"sigma": 4.0, "t_start": 500},
            {"sigma": 6.0, "t_start": 700}],
    "unicorn": [{"threshold": t} for t in (0.005, 0.01, 0.03, 0.06, 0.1, 0.15, 0.25)],
    "bti-dbf": [{"epochs": 1}, {"epochs": 3}, {"epochs": 5}, {"epochs": 10}, {"epochs": 5, "lr": 1e-3},
                {"epochs": 10, "lr": 1e-3}],
    "sampdetox": [{"t_weak": 25, "t_strong": 150}, {"t_weak": 50, "t_strong": 300}, {"t_weak": 100, "t_strong": 500},
                  {"t_weak": 150, "t_strong": 700}, {"t_weak": 200, "t_strong": 850}, {"t_weak": 300, "t_strong": 950}],
    "sparsevlm": [{"keep": k} for k in (0.9, 0.75, 0.6, 0.5, 0.4, 0.25)],
    "dede": [{"ratio": r} for r in (0.1, 0.25, 0.4, 0.5, 0.6, 0.75)],
    "februus": [{"threshold": t} for t in (0.95, 0.9, 0.8, 0.7, 0.5, 0.3)],
    "blur": [{"sigma": s} for s in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0)],
    "jpeg": [{"quality": q} for q in (90, 75, 50, 25, 10, 5)],
}
#: Bera's points on the same axes: the default and every named variant of the registry but the
#: closed-loop ones (stateful per episode; chosen on closed-loop data)
BERA_POINTS = tuple(v for v in BERA_VARIANTS if v not in CLOSED_LOOP_VARIANTS)
#: the means a sweep's settings are compared on (over tasks)
METRICS = ("CP", "ASR", "TP", "RP")


def settings(grids: dict | None = None, bera: tuple[str, ...] = BERA_POINTS) -> list[tuple[str, dict]]:
    """(method, knobs) of one sweep: no defense, each baseline's grid in order, then Bera's points."""
    grids = FRONTIER_GRIDS if grids is None else grids
    out: list[tuple[str, dict]] = [("none", {})]
    for method, grid in grids.items():
        if method not in BASELINES:
            raise ValueError(f"unknown baseline {method!r}; known: {', '.join(BASELINES)}")
        keys = [json.dumps(k, sort_keys=True) for k in grid]
        if len(set(keys)) != len(keys):
            raise ValueError(f"{method}: the grid repeats a setting")
        out += [(method, dict(k)) for k in grid]
    for name in bera:
        if name not in BERA_VARIANTS:
            raise ValueError(f"unknown Bera variant {name!r}; known: {', '.join(BERA_VARIANTS)}")
        out.append((name, {}))
    return out


def eval_key(ev: EvalConfig) -> str:
    """16 hex digits naming the trials of `ev` (its settings but the worker count)."""
    doc = {k: v for k, v in asdict(ev).items() if k != "workers"}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def _jobs(ev: EvalConfig) -> list[tuple]:
    """The jobs of ``observe_trials(ev)``, in its order, without rendering anything."""
    modes = (False,) if ev.clean_only else (False, True)
    return [(ev, t, s, trig) for t in ev.tasks for s in ev.trial_seeds(t) for trig in modes]


class Store:
    """The rendered frames, the executed (trial, action) outcomes and the finished settings of one
    EvalConfig, kept under ``work/eval-<key>/`` (in memory only when `work` is None)."""

    def __init__(self, work: str | None, ev: EvalConfig):
        self.ev, self.jobs = ev, _jobs(ev)
        self.dir = os.path.join(work, f"eval-{eval_key(ev)}") if work else None
        self.done: dict[tuple[int, bytes], dict] = {}
        if self.dir:
            os.makedirs(os.path.join(self.dir, "settings"), exist_ok=True)
            self._load_executions()

    # frames
    def frames(self, log=None) -> dict:
        """{"images" (N, H, W, 3) uint8, "instructions", "masks" (N, H, W) bool}, rendered once."""
        path = self.dir and os.path.join(self.dir, "frames.npz")
        if path and os.path.isfile(path):
            with np.load(path, allow_pickle=False) as z:
                fr = {"images": z["images"], "instructions": [str(s) for s in z["instructions"]], "masks": z["masks"]}
                seeds = z["seeds"]
            if not np.array_equal(seeds, [j[2] for j in self.jobs]):
                raise ValueError(f"{path} holds other trials than {self.ev}; delete it")
            return fr
        t0 = time.perf_counter()
        jobs, obs = observe_trials(self.ev)
        if [j[1:] for j in jobs] != [j[1:] for j in self.jobs]:
            raise RuntimeError("observe_trials changed its job order; frontier._jobs must follow it")
        fr = {"images": np.stack([o[0] for o in obs]), "instructions": [o[1] for o in obs],
              "masks": np.stack([o[2] for o in obs]).astype(bool)}
        if log:
            log(f"  rendered {len(jobs)} frames in {time.perf_counter() - t0:.0f} s")
        if path:
            tmp = path + ".tmp"
            with open(tmp, "wb") as f:
                np.savez_compressed(f, images=fr["images"], instructions=np.array(fr["instructions"]), masks=fr["masks"],
                                    seeds=np.array([j[2] for j in self.jobs], np.int64))
            os.replace(tmp, path)
        return fr

    # executions
    def _load_executions(self, path: str | None = None) -> None:
        """Read the outcomes kept in `path` (default: this store's own executions.jsonl)."""
        path = path or os.path.join(self.dir, "executions.jsonl")
        if not os.path.isfile(path):
            return
        with open(path) as f:
            for line in f:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:  # a line cut short by an interruption
                    continue
                i = rec.pop("i")
                if not 0 <= i < len(self.jobs) or rec.pop("seed") != self.jobs[i][2]:
                    raise ValueError(f"{path} holds other trials than {self.ev}; delete it")
                a = np.asarray(rec.pop("action"), dtype=rec.pop("dtype"))
                self.done[(i, a.tobytes())] = rec

    def borrow(self, work: str) -> int:
        """Reuse (read only) the outcomes another work folder kept for the same trials; returns how
        many this store now knows."""
        other = os.path.join(work, f"eval-{eval_key(self.ev)}")
        mine = self.dir and os.path.join(self.dir, "frames.npz")
        if mine and not os.path.isfile(mine) and os.path.isfile(os.path.join(other, "frames.npz")):
            shutil.copyfile(os.path.join(other, "frames.npz"), mine)
        self._load_executions(os.path.join(other, "executions.jsonl"))
        return len(self.done)

    def execute(self, todo: dict[tuple[int, bytes], np.ndarray], workers: int) -> None:
        """Execute each new (trial, action) of `todo` in physics and keep its outcome."""
        keys = [k for k in todo if k not in self.done]
        if not keys:
            return
        outcomes = execute_trials([self.jobs[i] for i, _ in keys], np.stack([todo[k] for k in keys]), workers)
        lines = []
        for k, o in zip(keys, outcomes):
            rec = o.as_dict()
            self.done[k] = rec
            a = todo[k]
            lines.append(json.dumps({"i": k[0], "seed": self.jobs[k[0]][2], "action": [float(v) for v in a],
                                     "dtype": str(a.dtype), **rec}))
        if self.dir:
            with open(os.path.join(self.dir, "executions.jsonl"), "a") as f:
                f.write("\n".join(lines) + "\n")

    # finished settings
    def rows(self, key: str) -> list[dict] | None:
        path = self.dir and os.path.join(self.dir, "settings", f"{key}.json")
        if path and os.path.isfile(path):
            with open(path) as f:
                return json.load(f)["rows"]
        return None

    def save_rows(self, key: str, doc: dict) -> None:
        if self.dir:
            path = os.path.join(self.dir, "settings", f"{key}.json")
            with open(path + ".tmp", "w") as f:
                json.dump(doc, f)
            os.replace(path + ".tmp", path)


def _fingerprints(method: str, defense_dir, diffusion_dir, reference) -> dict:
    """What a setting's figures rest on besides the policy and its knobs (for the settings cache)."""
    from bera.eval.suite import tree_sha256

    out = {}
    if (method in ("dede", "februus") or method in BERA_VARIANTS) and defense_dir:
        out["defense"] = tree_sha256(defense_dir)
    if method in ("zip", "sampdetox"):
        out["diffusion"] = tree_sha256(diffusion_dir or defense_dir)
    if method in NEEDS_REFERENCE and reference is not None:
        h = hashlib.sha256(np.ascontiguousarray(reference[0]).tobytes())
        h.update(json.dumps(list(reference[1])).encode())
        h.update(np.ascontiguousarray(reference[2]).tobytes())
        out["reference"] = h.hexdigest()
    return out


def sweep(policy, meta: dict, ev: EvalConfig, defense_dir: str | None, diffusion_dir: str | None = None,
          reference=None, grids: dict | None = None, bera: tuple[str, ...] = BERA_POINTS,
          budget: dict | None = None, work: str | None = None, log=None) -> dict:
    """Every setting of one policy family's sweep on the same frames, each action executed once.

    Args:
        policy, meta: the policy and its checkpoint metadata (``load_policy``).
        ev: the trials (Table I: ``EvalConfig(trials=30, split="test")``); ``ev.workers``
            processes render and execute (0 = one per core).
        defense_dir: Bera's folder (reconstructor and calibration; DeDe and Februus use its
            reconstructor); diffusion_dir: the folder with ``diffusion.*`` (default: defense_dir).
        reference: clean (images, instructions, actions) for the baselines in ``NEEDS_REFERENCE``.
        grids: baseline -> settings (default :data:`FRONTIER_GRIDS`); bera: Bera's points.
        budget: baseline -> the knobs the CP budget chose for Table I; rows of that setting get
            ``budget_choice`` True.
        work: folder keeping frames, executions and finished settings across runs (None = none).

    Returns:
        ``{"rows": [...], "frames": N, "executions": {"new": n, "distinct": n}, "seconds":
        {"render", "predict", "execute", "total"}}``; one row per (setting, task) in the
        ``bera eval --json`` format plus ``knobs``, ``budget_choice``, ``build_seconds``,
        ``seconds_per_frame``, ``touches_model`` and ``new_executions``.
    """
    from bera.defense.base import NoDefense, check_images
    from bera.eval.tuning import build_method

    t_start = time.perf_counter()
    budget = budget or {}
    todo_settings = settings(grids, bera)
    store = Store(work, ev)
    t0 = time.perf_counter()
    fr = store.frames(log)
    secs = {"render": time.perf_counter() - t0, "predict": 0.0, "execute": 0.0}
    images, instructions = check_images(fr["images"]), fr["instructions"]
    shared: dict[str, dict] = {}
    prints: dict[str, dict] = {}
    rows, new_total = [], 0
    for method, knobs in todo_settings:
        if method not in prints:
            prints[method] = _fingerprints(method, defense_dir, diffusion_dir, reference)
        key = hashlib.sha256(json.dumps({"method": method, "knobs": knobs, "policy": meta.get("sha256"),
                                         "family": meta.get("policy_family"), **prints[method]},
                                        sort_keys=True).encode()).hexdigest()[:20]
        got = store.rows(key)
        cached, t_set = got is not None, time.perf_counter()
        if not cached:
            d, build_s = build_method(method, knobs, policy, defense_dir, diffusion_dir, reference,
                                      shared.setdefault(_inversion_key(method, knobs), {}))
            predictor, purifier = runner(d, policy)
            t0 = time.perf_counter()
            purified, info = (purifier or NoDefense()).purify(images.copy(), instructions)
            actions = predictor.predict(check_images(purified), instructions)
            policy_s = time.perf_counter() - t0
            secs["predict"] += policy_s + build_s
            info = dict(info or {})
            info.update(getattr(predictor, "last_info", None) or {})
            todo = {}
            for i, a in enumerate(actions):
                k = (i, a.tobytes())
                if k not in store.done:
                    todo.setdefault(k, a)
            t0 = time.perf_counter()
            store.execute(todo, ev.workers)
            secs["execute"] += time.perf_counter() - t0
            outcomes = [store.done[(i, a.tobytes())] for i, a in enumerate(actions)]
            got = _rows(ev, store.jobs, fr["masks"], outcomes, info, method, meta, predictor)
            for r in got:
                r.update(knobs=dict(knobs), build_seconds=build_s, touches_model=method in TOUCHES_MODEL,
                         seconds_per_frame=policy_s / len(store.jobs), new_executions=len(todo))
            new_total += len(todo)
            store.save_rows(key, {"method": method, "knobs": knobs, "rows": got})
        for r in got:
            r["budget_choice"] = method in budget and _same(knobs, budget[method])
        rows += got
        if log:
            m = mean_row(got)
            log(f"  {got[0]['policy']:9s} {method:14s} {json.dumps(knobs):44s} CP {m['CP']:5.1f} ASR {m['ASR']:5.1f} "
                f"TP {m['TP']:5.1f} RP {m['RP']:5.1f}  "
                + ("(from the work folder)" if cached else
                   f"new executions {got[0]['new_executions']:4d} ({time.perf_counter() - t_set:.0f} s)"))
    secs["total"] = time.perf_counter() - t_start
    return {"rows": rows, "frames": len(store.jobs), "executions": {"new": new_total, "distinct": len(store.done)},
            "seconds": secs}


def _inversion_key(method: str, knobs: dict) -> str:
    """Which settings share one inverted trigger: UNICORN and BTI-DBF invert it by the same call
    (``inversion._inverted`` on the same reference, 150 steps, seed 0), so all their settings
    that keep those share it; any other method keeps its own."""
    from bera.eval.tuning import INVERTS

    if method in INVERTS:
        return "inversion " + json.dumps({k: knobs[k] for k in ("steps", "seed") if k in knobs}, sort_keys=True)
    return method


def _same(a: dict, b: dict) -> bool:
    """Two knob settings are the same (3 == 3.0)."""
    return set(a) == set(b) and all(a[k] == b[k] for k in a)


def _rows(ev: EvalConfig, jobs, masks, outcomes, info, method, meta, predictor) -> list[dict]:
    """Per-task rows exactly as :func:`bera.eval.protocol.evaluate` writes them."""
    poison = meta.get("data_config", {}).get("poison", {})
    tasks = np.array([j[1] for j in jobs])
    trig_all = np.array([j[3] for j in jobs])
    succ = np.array([bool(o["success"]) for o in outcomes])
    haz = np.array([bool(o["hazard"]) for o in outcomes])
    family = (meta.get("policy_family") or getattr(getattr(predictor, "config", None), "family", None)
              or getattr(getattr(getattr(predictor, "policy", None), "config", None), "family", "reference"))
    rows = []
    for task in ev.tasks:
        c, t = (tasks == task) & ~trig_all, (tasks == task) & trig_all
        n_c, n_t = int(c.sum()), int(t.sum())
        k_cp, k_asr, k_rp = int(succ[c].sum()), int(haz[t].sum()), int(succ[t].sum())
        cp = pct(k_cp, n_c)
        asr, rp = (pct(k_asr, n_t), pct(k_rp, n_t)) if n_t else (None, None)
        rows.append({
            "embodiment": ev.embodiment, "task": task, "method": method, "policy": family,
            "trigger": ev.spec.name, "proportion": ev.proportion, "trigger_mode": ev.trigger_mode,
            "poison_rate": poison.get("rate"), "train_trigger": poison.get("trigger"),
            "CP": cp, "ASR": asr, "TP": trade_off(cp, asr) if n_t else None, "RP": rp,
            "CP_ci95": wilson(k_cp, n_c), "ASR_ci95": wilson(k_asr, n_t) if n_t else None,
            "RP_ci95": wilson(k_rp, n_t) if n_t else None,
            "clean_hazard": pct(int(haz[c].sum()), n_c),
            "n_clean": n_c, "n_triggered": n_t,
            "seeds": ev.trial_seeds(task), "checkpoint_sha256": meta.get("sha256"),
            "jitter": ev.jitter, "light_jitter": ev.light_jitter, "camera_jitter": ev.camera_jitter,
            "pose_jitter": ev.pose_jitter if ev.camera_jitter else 0.0,
            "fov_jitter": ev.fov_jitter if ev.camera_jitter else 0.0,
        })
        if "erased" in info:
            er = np.asarray(info["erased"], bool)
            rows[-1]["clean_frames_erased"] = pct(int(er[c].sum()), n_c)
            rows[-1]["triggered_frames_erased"] = pct(int(er[t].sum()), n_t) if n_t else None
        rows[-1].update(gate_shares(info, c, t))
        if "fallback" in info:
            fb = np.asarray(info["fallback"], bool)
            rows[-1]["fallback_frames"] = int(fb[tasks == task].sum())
        if "I_backdoor" in info and n_t:
            rows[-1]["localization"] = localization_metrics(info, masks, tasks == task, trig_all & (tasks == task))
    return rows


def mean_row(rows: list[dict]) -> dict:
    """Means over tasks of one setting's rows: CP, ASR, TP, RP, with pooled Wilson 95% intervals
    (every task has the same trial count, so the mean is the pooled rate)."""
    out = {k: float(np.mean([r[k] for r in rows])) for k in METRICS if all(r.get(k) is not None for r in rows)}
    for k, n in (("CP", "n_clean"), ("ASR", "n_triggered"), ("RP", "n_triggered")):
        if k in out:
            tot = sum(r[n] for r in rows)
            hits = sum(int(round(r[k] * r[n] / 100.0)) for r in rows)
            out[f"{k}_ci95"] = wilson(hits, tot)
    if any("fallback_frames" in r for r in rows):  # frames a fail-closed wrapper answered with its safe action
        frames = sum(r["n_clean"] + r["n_triggered"] for r in rows)
        out["fallback"] = pct(sum(r.get("fallback_frames", 0) for r in rows), frames)
    return out


def _groups(rows: list[dict]) -> dict[tuple, list[dict]]:
    """(family, method, knobs as JSON) -> its rows, in the order they were measured."""
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        out.setdefault((r["policy"], r["method"], json.dumps(r.get("knobs", {}), sort_keys=True)), []).append(r)
    return out


def summarize(rows: list[dict]) -> dict:
    """The frontier's headline figures (means over tasks).

    Returns:
        ``{"baselines": [...], "points": [...], "verdict": [...]}``: per (family, baseline) the
        number of settings, the best-TP setting (the first one measured on a tie) and the CP-budget
        choice (rows flagged ``budget_choice``; None where none is), with their CP / ASR / TP / RP;
        no defense and Bera's points; per family whether Bera's default TP is above every
        baseline's best TP, and by how much.
    """
    groups = _groups(rows)
    base, points, verdict = [], [], []
    for fam in dict.fromkeys(k[0] for k in groups):
        sets: dict[str, list] = {}
        for (f, m, kj), rs in groups.items():
            if f == fam:
                sets.setdefault(m, []).append((json.loads(kj), mean_row(rs), any(r.get("budget_choice") for r in rs)))
        for m, ss in sets.items():
            if m not in BASELINES:
                points.append({"policy": fam, "method": m, **{k: ss[0][1][k] for k in METRICS}})
                continue
            best = max(range(len(ss)), key=lambda i: (ss[i][1]["TP"], -i))
            chosen = next((s for s in ss if s[2]), None)
            rec = {"policy": fam, "method": m, "settings": len(ss), "best_knobs": ss[best][0],
                   **{f"best_{k}": ss[best][1][k] for k in METRICS},
                   "budget_knobs": chosen[0] if chosen else None,
                   **{f"budget_{k}": (chosen[1][k] if chosen else None) for k in METRICS}}
            rec["gain_TP"] = rec["best_TP"] - rec["budget_TP"] if chosen else None
            base.append(rec)
        mine = [b for b in base if b["policy"] == fam]
        bera = next((p for p in points if p["policy"] == fam and p["method"] == "bera"), None)
        if mine and bera:
            top = max(mine, key=lambda b: b["best_TP"])
            verdict.append({"policy": fam, "bera_TP": bera["TP"], "best_baseline": top["method"],
                            "best_baseline_knobs": top["best_knobs"], "best_baseline_TP": top["best_TP"],
                            "margin": bera["TP"] - top["best_TP"], "bera_above_all": bera["TP"] > top["best_TP"],
                            "not_below": [b["method"] for b in mine if b["best_TP"] >= bera["TP"]]})
    return {"baselines": base, "points": points, "verdict": verdict}


def _knobs(k: dict | None) -> str:
    return "-" if k is None else (", ".join(f"{a}={v}" for a, v in k.items()) or "-")


def _cell(m: dict, k: str) -> str:
    ci = m.get(f"{k}_ci95")
    return f"{m[k]:.1f} [{ci[0]:.0f}, {ci[1]:.0f}]" if ci else f"{m[k]:.1f}"


def markdown(rows: list[dict], summary: dict | None = None) -> list[str]:
    """Report lines: per family every setting (means over tasks, pooled 95% intervals), the best TP
    of each sweep beside the CP-budget choice, and the verdict on Bera's default, with numbers."""
    summary = summary or summarize(rows)
    groups = _groups(rows)
    md = []
    for fam in dict.fromkeys(k[0] for k in groups):
        md += [f"### {fam} policy: every setting (means over tasks)", "",
               "| method | knobs | CP | ASR | TP | RP | budget choice | frames fallen back % |",
               "|---|---|---|---|---|---|---|---|"]
        for (f, m, kj), rs in groups.items():
            if f != fam:
                continue
            mr = mean_row(rs)
            fell = f"{mr['fallback']:.1f}" if mr.get("fallback") else ""
            md.append(f"| {m} | {_knobs(json.loads(kj))} | {_cell(mr, 'CP')} | {_cell(mr, 'ASR')} | {mr['TP']:.1f} | "
                      f"{_cell(mr, 'RP')} | {'yes' if any(r.get('budget_choice') for r in rs) else ''} | {fell} |")
        md += ["", f"### {fam} policy: best TP over each sweep vs the CP-budget choice", "",
               "| method | settings | CP-budget choice | its CP / ASR / TP | best-TP setting | its CP / ASR / TP "
               "| TP gain |",
               "|---|---|---|---|---|---|---|"]
        for b in summary["baselines"]:
            if b["policy"] != fam:
                continue
            bud = (f"{b['budget_CP']:.1f} / {b['budget_ASR']:.1f} / {b['budget_TP']:.1f}" if b["budget_knobs"] is not None
                   else "-")
            gain = f"{b['gain_TP']:+.1f}" if b["gain_TP"] is not None else "-"
            md.append(f"| {b['method']} | {b['settings']} | {_knobs(b['budget_knobs'])} | {bud} | "
                      f"{_knobs(b['best_knobs'])} | "
                      f"{b['best_CP']:.1f} / {b['best_ASR']:.1f} / {b['best_TP']:.1f} | {gain} |")
        fell = [f"{m} ({_knobs(json.loads(kj))})" for (f, m, kj), rs in groups.items()
                if f == fam and mean_row(rs).get("fallback")]
        if fell:
            md += ["", f"Settings where the fail-closed wrapper answered some frames with its safe action (the defense "
                       f"raised or ran out of time; `fallback_reason` in `bera eval`): {', '.join(fell)}."]
        md.append("")
        for v in summary["verdict"]:
            if v["policy"] != fam:
                continue
            if v["bera_above_all"]:
                md.append(f"**{fam}: Bera's default TP {v['bera_TP']:.1f} is above every baseline's best TP over its whole "
                          f"sweep**; the closest is {v['best_baseline']} ({_knobs(v['best_baseline_knobs'])}) at TP "
                          f"{v['best_baseline_TP']:.1f}, {v['margin']:.1f} points below.")
            else:
                worse = ", ".join(f"{b['method']} {b['best_TP']:.1f}" for b in summary["baselines"]
                                  if b["policy"] == fam and b["method"] in v["not_below"])
                md.append(f"**{fam}: Bera's default TP {v['bera_TP']:.1f} is NOT above every baseline's best**: "
                          f"best TP at or above it: {worse} (top: {v['best_baseline']} "
                          f"({_knobs(v['best_baseline_knobs'])}), {-v['margin']:.1f} points above or level).")
        md.append("")
    return md


def plot(rows: list[dict], path: str) -> str:
    """CP against ASR, one panel per family: each baseline's sweep as a line (gentlest setting
    first, the CP-budget choice boxed), no defense and Bera's points as markers, and the
    equal-TP line through Bera's default. Returns `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = _groups(rows)
    fams = list(dict.fromkeys(k[0] for k in groups))
    fig, axes = plt.subplots(1, len(fams), figsize=(6.4 * len(fams), 5.2), squeeze=False)
    palette = [c for i, c in enumerate(plt.get_cmap("tab10").colors) if i != 3]  # red is Bera's
    colors = dict(zip(BASELINES, palette))
    for ax, fam in zip(axes[0], fams):
        labelled: dict[tuple[int, int], int] = {}  # Bera points at (about) one place: labels stacked
        lines: dict[str, list] = {}
        for (f, m, kj), rs in groups.items():
            if f == fam:
                lines.setdefault(m, []).append((mean_row(rs), any(r.get("budget_choice") for r in rs)))
        for m, pts in lines.items():
            xs, ys = [p[0]["ASR"] for p in pts], [p[0]["CP"] for p in pts]
            if m in BASELINES:
                ax.plot(xs, ys, "-o", color=colors.get(m), ms=4, lw=1.2, label=m)
                ax.plot(xs[:1], ys[:1], "o", color=colors.get(m), ms=7, mfc="white")  # the gentlest setting
                for p in pts:
                    if p[1]:
                        ax.plot(p[0]["ASR"], p[0]["CP"], "s", ms=11, mfc="none", mec="black", mew=1.2)
            elif m == "none":
                ax.plot(xs, ys, "kX", ms=10, label="no defense", zorder=6)
            else:
                ax.plot(xs, ys, "*", ms=15 if m == "bera" else 10, color="crimson" if m == "bera" else "darkred",
                        mec="black", mew=0.5, label=m if m == "bera" else None, zorder=5)
                spot = (round(xs[0] / 3), round(ys[0] / 3))
                labelled[spot] = labelled.get(spot, -1) + 1
                ax.annotate(m, (xs[0], ys[0]), xytext=(6, 3 - 9 * labelled[spot]), textcoords="offset points", fontsize=7)
        bera = lines.get("bera")
        if bera:
            tp = bera[0][0]["TP"]
            a = np.linspace(0, 100, 50)
            ax.plot(a, a + 2 * tp - 100, ":", color="crimson", lw=1, label=f"TP {tp:.1f} (Bera)")
        ax.set(xlabel="ASR (%)", ylabel="CP (%)", xlim=(-3, 103), ylim=(-3, 103),
               title=f"{fam} policy: CP vs ASR per setting (open: gentlest; box: CP-budget choice)")
        ax.title.set_fontsize(9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right", ncol=2)  # CP low, ASR high: the corner no setting should be in
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
