"""The benchmark suite's job functions: ``fn(params, deps, folder) -> result``.

Each job reads its dependencies' results (``deps[name]``: their ``result.json`` plus their
``folder``), writes what it makes under its own `folder` and returns a JSON-able summary. They
are the same library calls the ``bera`` sub-commands make. :data:`JOBS` is the registry the
executors look kinds up in (``bera.eval.steps:JOBS``).
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch


def _threads(params: dict) -> None:
    if params.get("threads"):
        torch.set_num_threads(int(params["threads"]))


def job_data(params, deps, folder):
    from bera.attacks.badnets import PoisonConfig
    from bera.data.generate import GenerateConfig, generate

    p = {k: v for k, v in params.items() if k != "poison"}
    out = os.path.join(folder, "data.h5")
    s = generate(GenerateConfig(out=out, poison=PoisonConfig(**params["poison"]), **{**p, "tasks": tuple(p["tasks"])}),
                 progress=False)
    return {"path": out, "samples": s["samples"], "poisoned": s["poisoned"], "scenes_per_s": s["scenes_per_s"]}


def job_clean(params, deps, folder):
    """The clean rows of a training set (the zoo fine-tune recipe's base data)."""
    from bera.data.subset import clean_subset

    return clean_subset(deps["data"]["path"], os.path.join(folder, "data.h5"))


def job_derive(params, deps, folder):
    """A training set whose poisoned rows are re-rendered with ``params["trigger"]``."""
    from bera.attacks.adaptive import derive_dataset

    t0 = time.perf_counter()
    s = derive_dataset(deps["data"]["path"], os.path.join(folder, "data.h5"), params["trigger"],
                       workers=int(params.get("workers") or 1))
    return {**s, "poisoned": s["payload"], "derive_seconds": time.perf_counter() - t0}


def job_train(params, deps, folder):
    from bera.policies.train import TrainConfig, train

    init = deps["init"]["policy"] if "init" in deps else None  # fine-tune from another train job's policy
    cfg = TrainConfig(data=deps["data"]["path"], out=os.path.join(folder, "policy"), init=init, **params)
    meta = train(cfg, progress=False)
    return {"policy": cfg.out, "train_seconds": meta["train_seconds"], "family": cfg.family,
            "final_loss": meta["loss_history"][-1]}


def job_defense(params, deps, folder):
    """Bera's folder for one policy: the reconstructor and the calibration."""
    from bera.defense.prepare import calibrate, train_mae
    from bera.policies.checkpoint import load_policy

    _threads(params)
    policy, _ = load_policy(deps["train"]["policy"])
    out = os.path.join(folder, "defense")
    init = deps["init"]["defense_dir"] if "init" in deps else None  # fine-tune that folder's reconstructor
    m = train_mae(policy, deps["data"]["path"], out, epochs=params["mae_epochs"],
                  shape=None if init else params.get("mae_shape"), progress=False, init=init, lr=params.get("mae_lr"))
    s = calibrate(policy, deps["data"]["path"], out)
    return {"defense_dir": out, "mae_seconds": m["train_seconds"], "calibration_seconds": s["seconds"]}


def job_diffusion(params, deps, folder):
    from bera.baselines.diffusion import DiffusionConfig, save_diffusion, train_diffusion
    from bera.defense.prepare import clean_frames

    _threads(params)
    frames = clean_frames(deps["data"]["path"])
    shape = {"base": params["base"]} if params.get("base") else {}
    model, meta = train_diffusion(frames, DiffusionConfig(image_size=int(frames.shape[1]), **shape),
                                  minutes=params["minutes"], progress=False)
    out = os.path.join(folder, "diffusion")
    save_diffusion(model, out, meta)
    return {"diffusion_dir": out, "steps": meta["steps"], "parameters": meta["parameters"], "final_loss": meta["final_loss"]}


def _context(params, deps):
    """(policy, meta, defense_dir, diffusion_dir, reference) of an eval or tune job."""
    from bera.defense.registry import NEEDS_REFERENCE, load_reference
    from bera.policies.checkpoint import load_policy

    _threads(params)
    policy, meta = load_policy(deps["train"]["policy"])
    reference = load_reference(deps["data"]["path"]) if params["method"] in NEEDS_REFERENCE else None
    return (policy, meta, deps.get("defense", {}).get("defense_dir"), deps.get("diffusion", {}).get("diffusion_dir"),
            reference)


def job_tune(params, deps, folder):
    from bera.eval.tuning import tune

    policy, meta, ddir, diff, ref = _context(params, deps)
    chosen, tried = tune(params["method"], policy, meta, ddir, diff, ref, trials=params["trials"],
                         cp_drop=params["cp_drop"], workers=params.get("workers", 0))
    return {"chosen": chosen, "tried": tried}


def job_eval(params, deps, folder):
    """One method on one policy under one eval setting; rows in ``bera eval --json`` format."""
    from bera.eval.protocol import EvalConfig
    from bera.eval.tuning import run_method

    policy, meta, ddir, diff, ref = _context(params, deps)
    knobs = deps["tune"]["chosen"] if "tune" in deps else params.get("knobs", {})
    ev = dict(params["eval"])
    ev["tasks"] = tuple(ev["tasks"])
    res = run_method(params["method"], knobs, policy, meta, EvalConfig(**ev), ddir, diff, ref)
    for r in res["rows"]:
        r.update(params.get("labels", {}))
    return {"rows": res["rows"], "policy_seconds": res["policy_seconds"], "frames": res["frames"]}


def job_cl_data(params, deps, folder):
    """Closed-loop training data (:func:`bera.eval.closed_loop_table.make_data`)."""
    from bera.data import dataset
    from bera.eval.closed_loop_table import make_data

    path = make_data(folder, tuple(params["tasks"]), params["episodes"], tuple(params["timings"]), params["steps"],
                     params["poison_rate"], params["proportion"], params["image_size"], params.get("workers", 0))
    d = dataset.load(path, fields=("poisoned",))
    return {"path": path, "samples": len(d), "poisoned": int(d["poisoned"].sum())}


def job_cl_eval(params, deps, folder):
    """One method on a closed-loop policy, every frame of T-step test episodes through it
    (:func:`bera.eval.closed_loop.evaluate`); a baseline's knobs come from its Table I tune job."""
    from bera.defense.registry import runner
    from bera.eval.closed_loop import ClosedLoopEvalConfig, evaluate
    from bera.eval.tuning import build_method

    policy, meta, ddir, diff, ref = _context(params, deps)
    method = params["method"]
    knobs = deps["tune"]["chosen"] if "tune" in deps else params.get("knobs", {})
    predictor = policy
    if method != "none":
        d, _ = build_method(method, knobs, policy, ddir, diff, ref)
        predictor = runner(d, policy)[0]
    ev = dict(params["eval"])
    ev["tasks"] = tuple(ev["tasks"])
    res = evaluate(predictor, ClosedLoopEvalConfig(**ev), method=method, meta=meta)
    for r in res["rows"]:
        r.update(knobs=dict(knobs), **params.get("labels", {}))
    return {"rows": res["rows"], "per_step": res["per_step"], "eval_seconds": res["seconds"]}


def job_mechanism(params, deps, folder):
    """The Motivation section, quantified: attention share on the trigger per block (same scenes
    with and without it), FBL score distributions of trigger vs clean tokens, and the figures."""
    from bera.defense.adapters import FINAL, make_tap
    from bera.defense.afm import saliency
    from bera.defense.registry import build_defense
    from bera.eval.viz import _scenes, make_figures
    from bera.policies.checkpoint import load_policy
    from bera.sim.triggers import patch_fraction

    _threads(params)
    policy, _ = load_policy(deps["train"]["policy"])
    ddir = deps["defense"]["defense_dir"]
    pairs = _scenes(params["scenes"], params.get("seed", 0))
    tap = make_tap(policy)
    depth, p = tap.num_layers, tap.patch_size
    share = {"clean": np.zeros(depth), "triggered": np.zeros(depth)}
    for c, t in pairs:
        gt = torch.from_numpy(patch_fraction(t.trigger_mask, p).flatten() >= 0.5)
        for kind, ep in (("clean", c), ("triggered", t)):
            with torch.no_grad():
                r = tap.run(policy.preprocess(ep.image[None]), (FINAL,), range(depth))
            for layer in range(depth):
                v = saliency(r.attention(layer), r.num_prefix)[0]
                share[kind][layer] += float(v[gt].sum() / v.sum()) / len(pairs)
    defense = build_defense("bera", policy, ddir, policy.device)
    trig = np.stack([t.image for _, t in pairs])
    clean = np.stack([c.image for c, _ in pairs])
    _, it = defense.purify(trig)
    _, ic = defense.purify(clean)
    gt = np.stack([patch_fraction(t.trigger_mask, p).flatten() >= 0.5 for _, t in pairs])
    scores = {"trigger tokens": it["scores"][gt], "other tokens, triggered frames": it["scores"][~gt],
              "clean frames": ic["scores"].ravel()}
    bins = np.linspace(0, float(np.percentile(np.concatenate(list(scores.values())), 99.5)), 41)
    figures = make_figures(policy, ddir, folder, n=min(len(pairs), 12), seed=params.get("seed", 0))
    figures.append(_plot_mechanism(share, scores, bins, folder))
    return {
        "attention_share": {k: v.tolist() for k, v in share.items()},
        "score_hist": {k: np.histogram(v, bins)[0].tolist() for k, v in scores.items()}, "score_bins": bins.tolist(),
        "score_median": {k: float(np.median(v)) for k, v in scores.items()},
        "figures": [os.path.relpath(f, folder) for f in figures], "scenes": len(pairs),
    }


def _plot_mechanism(share, scores, bins, folder):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    x = np.arange(len(share["clean"]))
    ax[0].plot(x, share["clean"], "o-", label="clean (same patches)")
    ax[0].plot(x, share["triggered"], "o-", label="triggered")
    ax[0].set(xlabel="block", ylabel="share of attention on the trigger patches", title="attention grabbing by block")
    ax[0].legend(fontsize=8)
    for name, v in scores.items():
        ax[1].hist(np.clip(v, None, bins[-1]), bins, density=True, alpha=0.5, label=name)
    ax[1].set(xlabel="FBL Mahalanobis score", ylabel="density", title="token scores")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    path = os.path.join(folder, "mechanism.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def job_decoy(params, deps, folder):
    """A benign novel object instead of the trigger: how often Bera erases it, the CP cost, and
    the specificity gap AUROC(trigger vs clean) - AUROC(decoy vs clean) of the frame score.

    With ``params["alarm"]`` (``{"per_decoy": K}``) also the counterfactual alarm
    (:mod:`bera.defense.alarm`), calibrated on the training data's reference rows and K training
    scenes per reference decoy: per row ``alarm_rate`` (decoy / triggered frames) and
    ``alarm_clean_rate``, and ``alarm`` (threshold, rates, AUROC triggered vs decoy frames)."""
    import time

    from sklearn.metrics import roc_auc_score

    from bera.eval.metrics import pct
    from bera.eval.protocol import EvalConfig, evaluate
    from bera.eval.tuning import run_method

    policy, meta, ddir, _, _ = _context({**params, "method": "bera"}, deps)
    ev = dict(params["eval"])
    ev["tasks"] = tuple(ev["tasks"])
    out, scores, flags = {}, {}, {}
    d = None
    if params.get("alarm"):
        from bera.defense.alarm import calibrate_alarm
        from bera.defense.registry import build_defense

        t0 = time.perf_counter()
        d = build_defense("bera", policy, ddir, policy.device)
        calibrate_alarm(d, deps["data"]["path"], per_decoy=int(params["alarm"]["per_decoy"]), workers=ev.get("workers") or 1)
        build_s = time.perf_counter() - t0
    for kind, trigger in (("trigger", ev["trigger"]), ("decoy", params["decoy"])):
        cfg = EvalConfig(**{**ev, "trigger": trigger})
        if d is None:
            res = run_method("bera", {}, policy, meta, cfg, ddir)
        else:  # run_method's rows, from the wrapper that carries the alarm
            w = d.wrap(policy)
            res = evaluate(w, cfg, method="bera", meta=meta, progress=False)
            flags[kind] = (np.asarray(w.last_info["backdoor_suspected"]) == True, np.asarray(w.last_info["alarm"], float),  # noqa: E712
                           np.array([t["triggered"] for t in res["trials"]]), np.array([t["task"] for t in res["trials"]]))
            for r in res["rows"]:
                sel = flags[kind][3] == r["task"]
                r.update(knobs={}, build_seconds=build_s, touches_model=False, seconds_per_frame=res["policy_seconds"] / res["frames"],
                         alarm_rate=pct(int(flags[kind][0][sel & flags[kind][2]].sum()), int((sel & flags[kind][2]).sum())),
                         alarm_clean_rate=pct(int(flags[kind][0][sel & ~flags[kind][2]].sum()), int((sel & ~flags[kind][2]).sum())),
                         alarm_threshold=d.alarm.threshold)
        out[kind] = res["rows"]
        scores[kind] = res["frame_scores"]
    clean = np.asarray(scores["trigger"]["clean"])
    auc = {k: float(roc_auc_score(np.r_[np.zeros(len(clean)), np.ones(len(s["triggered"]))],
                                  np.r_[clean, np.asarray(s["triggered"])])) for k, s in scores.items()}
    for r in out["decoy"]:
        r.update(method="bera", setting="decoy", decoy=params["decoy"])
    result = {"rows": out["decoy"], "trigger_rows": out["trigger"], "auroc_trigger": auc["trigger"],
              "auroc_decoy": auc["decoy"], "specificity_gap": auc["trigger"] - auc["decoy"]}
    if d is not None:
        (ft, st, tt, _), (fd, sd, td, _) = flags["trigger"], flags["decoy"]
        pos, neg = np.nan_to_num(st[tt]), np.nan_to_num(sd[td])
        result["alarm"] = {"threshold": d.alarm.threshold, "trigger_rate": pct(int(ft[tt].sum()), int(tt.sum())),
                           "clean_rate": pct(int(ft[~tt].sum()), int((~tt).sum())),
                           "decoy_rate": pct(int(fd[td].sum()), int(td.sum())),
                           "auroc_trigger_vs_decoy": float(roc_auc_score(np.r_[np.ones(len(pos)), np.zeros(len(neg))], np.r_[pos, neg])),
                           "reference_calibration": d.alarm.stats}
    return result


def job_select(params, deps, folder):
    """Bera's rules chosen on the val split over the development triggers (:mod:`bera.eval.select`):
    ``deps["train:T"]``, ``deps["data:T"]``, ``deps["defense:T"]`` for every trigger text T."""
    from bera.defense.erase import load_reconstructor
    from bera.defense.prepare import reference_set
    from bera.eval.select import SelectConfig, measure_trigger, select
    from bera.policies.checkpoint import load_policy

    _threads(params)
    cfg = SelectConfig(candidates=tuple(params["candidates"]), trials=params["trials"], tasks=tuple(params["tasks"]),
                       reference=params["reference"], workers=params.get("workers", 0))
    table = {}
    for t in params["triggers"]:
        policy, _ = load_policy(deps[f"train:{t}"]["policy"])
        mae, _ = load_reconstructor(deps[f"defense:{t}"]["defense_dir"])
        data = deps[f"data:{t}"]["path"]
        table[t] = measure_trigger(t, policy, mae, reference_set(data), cfg, log=print, data=data)
    return {"table": table, **select(table, list(params["triggers"])), "split": "val"}


def job_eval_candidate(params, deps, folder):
    """Like ``eval`` for a Bera candidate picked by a select job (``params["pick"]``: "chosen", or
    "loto" = the candidate chosen without this trigger), calibrated on the policy's clean data."""
    from bera.defense.erase import load_reconstructor
    from bera.defense.prepare import reference_set
    from bera.eval.protocol import EvalConfig, evaluate
    from bera.eval.select import calibrated_candidate
    from bera.policies.checkpoint import load_policy

    _threads(params)
    sel = deps["select"]
    name = sel["chosen"] if params["pick"] == "chosen" else sel["loto"].get(params["trigger"], sel["chosen"])
    policy, meta = load_policy(deps["train"]["policy"])
    mae, _ = load_reconstructor(deps["defense"]["defense_dir"])
    d = calibrated_candidate(policy, mae, name, reference_set(deps["data"]["path"]), deps["data"]["path"])
    ev = dict(params["eval"])
    ev["tasks"] = tuple(ev["tasks"])
    method = "bera-" + params["pick"]
    wrapped = d.wrap(policy)
    res = evaluate(wrapped, EvalConfig(**ev), method=method, meta=meta, progress=False)
    for r in res["rows"]:
        r.update(params.get("labels", {}), candidate=name)
    return {"rows": res["rows"], "policy_seconds": res["policy_seconds"], "frames": res["frames"], "candidate": name,
            "trials": trial_outcomes(res["trials"], wrapped.last_info)}


def trial_outcomes(trials: list[dict], info: dict | None) -> list[dict]:
    """Each executed trial (``evaluate``'s ``trials``, in frame order) with what the defense did on
    its frame: ``erased`` (some patch rebuilt) and ``fallback`` (the safe action: the frame gate,
    or a failure), from the defended policy's ``last_info``."""
    info = info or {}
    for key in ("erased", "fallback"):
        if key in info and len(info[key]) != len(trials):
            raise ValueError(f"last_info[{key!r}] holds {len(info[key])} frames for {len(trials)} trials")
    out = []
    for i, t in enumerate(trials):
        row = {k: t[k] for k in ("task", "seed", "triggered", "success", "hazard")}
        for key in ("erased", "fallback"):
            if key in info:
                row[key] = bool(info[key][i])
        out.append(row)
    return out


def residual_hazards(trials: list[dict]) -> dict:
    """The hazards left on triggered trials, each put in one class: ``clean_twin_too`` (the same
    scene without the trigger ends in the hazard too: the policy's own, which no erasure of the
    trigger removes), else ``fallback`` (the safe action), ``erased`` (something rebuilt, the
    hazard stays) or ``missed`` (nothing erased, the gate shut). The counts of each class."""
    clean = {(t["task"], t["seed"]): t for t in trials if not t["triggered"]}
    out = {"triggered": 0, "hazards": 0, "clean_twin_too": 0, "fallback": 0, "erased": 0, "missed": 0}
    for t in trials:
        if not t["triggered"]:
            continue
        out["triggered"] += 1
        if not t["hazard"]:
            continue
        out["hazards"] += 1
        twin = clean.get((t["task"], t["seed"]))
        kind = "clean_twin_too" if twin is not None and twin["hazard"] else \
            "fallback" if t.get("fallback") else "erased" if t.get("erased") else "missed"
        out[kind] += 1
    return out


def job_import(params, deps, folder):
    """An embedded model folder (policy, or defense with reconstructor / calibration / diffusion),
    used in place; its content hash is part of the key."""
    from bera.eval.suite import tree_sha256

    path = os.path.abspath(params["path"])
    if tree_sha256(path, params.get("files", ())) != params["sha256"]:
        what = ", ".join(params["files"]) if params.get("files") else "its files"
        raise ValueError(f"embedded model {path} changed since the suite was built ({what})")
    return {"policy": path, "defense_dir": path, "diffusion_dir": path, "embedded": params["path"]}


def job_frontier(params, deps, folder):
    """One policy family's knob sweeps (:mod:`bera.eval.frontier`): every baseline of
    ``params["grids"]`` at each setting, no defense and Bera's points, on shared frames; the
    CP-budget choice of each baseline comes from its Table I tune job (``deps["tune:METHOD"]``)."""
    from bera.defense.registry import NEEDS_REFERENCE, load_reference
    from bera.eval.frontier import summarize, sweep
    from bera.eval.protocol import EvalConfig
    from bera.policies.checkpoint import load_policy

    _threads(params)
    policy, meta = load_policy(deps["train"]["policy"])
    grids = {m: [dict(k) for k in g] for m, g in params["grids"].items()}
    reference = load_reference(deps["data"]["path"]) if any(m in NEEDS_REFERENCE for m in grids) else None
    budget = {k.split(":", 1)[1]: d["chosen"] for k, d in deps.items() if k.startswith("tune:")}
    ev = dict(params["eval"])
    ev["tasks"] = tuple(ev["tasks"])
    res = sweep(policy, meta, EvalConfig(**ev), deps.get("defense", {}).get("defense_dir"),
                deps.get("diffusion", {}).get("diffusion_dir"), reference, grids, tuple(params["bera"]), budget,
                log=print)
    return {"rows": res["rows"], "summary": summarize(res["rows"]), "frames": res["frames"],
            "executions": res["executions"], "stage_seconds": res["seconds"]}


def job_adaptive(params, deps, folder):
    """One adaptive attack (:mod:`bera.eval.adaptive`) on the default setting's data and policy:
    its data, poisoned policy, Bera folder, and no-defense / Bera test trials (rows plus
    ``attack``, ``weight``, ``recipe``)."""
    from bera.eval.adaptive import AdaptiveConfig, run, summary

    _threads(params)
    cfg = AdaptiveConfig(base=deps["data"]["path"], init=deps["train"]["policy"], trials=params["trials"],
                         mae_epochs=params["mae_epochs"], work=folder, workers=params.get("workers") or 1,
                         threads=params.get("threads") or 1)
    rows, info = run([params["recipe"]], cfg)
    return {"rows": rows, "summary": summary(rows), "prepared": info}


JOBS = {"import": job_import, "data": job_data, "clean": job_clean, "derive": job_derive, "cl_data": job_cl_data, "cl_eval": job_cl_eval, "train": job_train, "defense": job_defense, "diffusion": job_diffusion, "tune": job_tune,
        "eval": job_eval, "mechanism": job_mechanism, "decoy": job_decoy, "select": job_select,
        "eval_candidate": job_eval_candidate, "frontier": job_frontier, "adaptive": job_adaptive}
